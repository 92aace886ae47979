"""`deformreg register-sequence`: a sequence registered locally, no server; and `deformreg submit
--sequence`, the same on a server (a sequence job).

    deformreg register-sequence FRAME [FRAME ...] [--template T] [--urshape] [--params P.json]
                                [-o OUT.json] [--glb OUT.glb] [--frame-rate F] [--npz OUT.npz] [--threads N]

Frames are registered in the order given (sort your file names). Without --template the first frame is
the template (or, with --urshape, an urshape built from all frames). OUT.json is the service's result.json
(service.exports.export.sequence_json_bytes): the template (and an urshape's origin of every point), per frame the
deformed template vertices (template order), the correspondences (target points, weights) and the metrics,
plus the node trajectories; --glb writes the animated GLB (a morph target per frame), --npz the arrays
compactly.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_ERROR = 1
EXIT_USAGE = 2


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("register-sequence", help="register a template into every frame of a sequence, locally")
    p.add_argument("frames", nargs="+", help="frame meshes or point clouds, in time order")
    p.add_argument("--template", help="template mesh or point cloud (default: the first frame)")
    p.add_argument("--urshape", action="store_true", help="without --template: build an urshape from the frames")
    p.add_argument("--params", help="JSON file of SequenceParams fields (registration: RegistrationParams fields)")
    p.add_argument("-o", "--output", default="sequence.json", help="result JSON to write")
    p.add_argument("--glb", help="also write the animated GLB (the template, a morph target per frame) here")
    p.add_argument("--frame-rate", type=float, default=10.0, help="the GLB animation's frames per second")
    p.add_argument("--npz", help="also write the arrays to this .npz")
    p.add_argument("--threads", type=int, help="threads the solve starts, KD-tree queries included (default: up "
                                               "to 4, by the machine's cores; the results are the same for any "
                                               "value); numpy's BLAS threads are set apart, by OPENBLAS_NUM_THREADS")
    p.set_defaults(run=run)
    return p


def _bad_frame_rate(rate: float) -> bool:
    """Whether --frame-rate is outside the GLB animation's range (said on stderr)."""
    from ..exports.gltf_animation import MAX_FRAME_RATE, MIN_FRAME_RATE
    if MIN_FRAME_RATE <= rate <= MAX_FRAME_RATE:
        return False
    print(f"deformreg: --frame-rate must be in [{MIN_FRAME_RATE:g}, {MAX_FRAME_RATE:g}]", file=sys.stderr)
    return True


def unwritable(paths) -> str | None:
    """Why one of the output paths cannot be written (checked before a long solve), or None."""
    for path in paths:
        if path is None:
            continue
        parent = Path(path).resolve().parent
        if not parent.is_dir():
            return f"{path}: the folder {parent} does not exist"
        if Path(path).is_dir():
            return f"{path} is a folder"
    return None


def run(args: argparse.Namespace) -> int:
    import numpy as np

    import solver
    from solver import DeformregError

    from ..exports.export import json_safe, sequence_json_bytes, template_colors
    from ..exports.gltf_animation import animated_glb_bytes

    if args.urshape and args.template:
        print("deformreg: --urshape builds the template from the frames: drop --template or --urshape",
              file=sys.stderr)
        return EXIT_USAGE
    if _bad_frame_rate(args.frame_rate):
        return EXIT_USAGE
    if args.threads is not None and args.threads < 1:
        print("deformreg: --threads must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    problem = unwritable([args.output, args.glb, args.npz])
    if problem:
        print(f"deformreg: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        params = (solver.SequenceParams.model_validate_json(Path(args.params).read_bytes()) if args.params
                  else solver.SequenceParams())
        if args.urshape:
            params = params.model_copy(update={"urshape": True})
        if params.urshape and args.template:
            print("deformreg: urshape builds the template from the frames: drop --template or urshape",
                  file=sys.stderr)
            return EXIT_USAGE
        frames = [solver.load_surface(f, name=f) for f in args.frames]
        template = solver.load_surface(args.template, name=args.template) if args.template else None
    except (OSError, ValueError, DeformregError) as exc:
        print(f"deformreg: {exc}", file=sys.stderr)
        return EXIT_ERROR

    from .terminal import ProgressLine
    line = ProgressLine()      # redrawn on a terminal, a line per stage change in a log

    def progress(p) -> None:
        where = f"pass {p.iteration}" if p.stage == "refine" else f"frame {p.frame + 1}/{p.num_frames}"
        line.update(f"{p.stage} {where}", 0, 1, p.iteration, p.energy, p.fraction)

    try:
        result = solver.register_sequence(template, frames, params, progress=progress, threads=args.threads)
    except DeformregError as exc:
        line.close()
        print(f"deformreg: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        line.close()
        print("deformreg: interrupted", file=sys.stderr)
        return 130
    line.close()
    try:
        metrics = json_safe(result.metrics())                                          # NaN -> null
        Path(args.output).write_bytes(sequence_json_bytes(result, metrics))
        written = [args.output]
        if args.glb:
            Path(args.glb).write_bytes(animated_glb_bytes(result.template_vertices, result.template_faces,
                                                          np.stack([f.vertices for f in result.frames]),
                                                          args.frame_rate,
                                                          colors=template_colors(result, template, frames)))
            written.append(args.glb)
        if args.npz:
            np.savez_compressed(args.npz, vertices=np.stack([f.vertices for f in result.frames]),
                                target_points=np.stack([f.target_points for f in result.frames]),
                                weights=np.stack([f.weights for f in result.frames]),
                                node_trajectories=result.node_trajectories,
                                template_vertices=result.template_vertices)
            written.append(args.npz)
    except OSError as exc:
        print(f"deformreg: could not write the result: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print("wrote " + ", ".join(written))
    return 0


def submit(args: argparse.Namespace) -> int:
    """`deformreg submit --sequence FRAME ... [--template T] [--urshape] [--wait]`: a sequence job on a server."""
    from ..client import Client, ServiceError
    from .terminal import ProgressLine

    try:
        params = json.loads(Path(args.params).read_text()) if args.params else {}
    except (OSError, ValueError) as exc:
        print(f"deformreg: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.urshape and args.template:
        print("deformreg: --urshape builds the template from the frames: drop --template or --urshape",
              file=sys.stderr)
        return EXIT_USAGE
    if args.landmarks:
        print("deformreg: --landmarks is for registration jobs; sequence jobs take landmarks in the API "
              "(POST /v1/sequence-jobs)", file=sys.stderr)
        return EXIT_USAGE
    missing = [f for f in [*([args.template] if args.template else []), *args.inputs] if not Path(f).is_file()]
    if missing:
        print(f"deformreg: no such file: {', '.join(missing)}", file=sys.stderr)
        return EXIT_USAGE
    if _bad_frame_rate(args.frame_rate):
        return EXIT_USAGE
    stem = Path(args.inputs[0]).stem
    glb = Path(args.output or f"{stem}-sequence.glb")
    doc = Path(args.json_out or glb.with_suffix(".json"))
    problem = unwritable([glb, doc]) if args.wait else None      # checked before the uploads and the solve
    if problem:
        print(f"deformreg: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if args.urshape:
        params["urshape"] = True
    line = ProgressLine()
    job_id = None
    with Client(args.server, api_key=args.api_key) as client:
        try:
            template = client.upload(Path(args.template)) if args.template else None
            frames = [client.upload(Path(f)) for f in args.inputs]
            print(f"uploaded {len(frames)} frames" + (f" and the template {args.template}" if template else ""),
                  file=sys.stderr)
            job = client.submit_sequence(frames, template, params, frame_rate=args.frame_rate)
            job_id = job.id
            print(f"sequence job {job_id}: {job.status.value}", file=sys.stderr)
            if not args.wait:
                print(job_id)
                return 0

            def show(j) -> None:
                p = j.progress
                if p:
                    line.update(f"{p.stage} {p.frames_done}/{p.num_frames}", 0, 1, p.iteration, p.energy, p.fraction)

            job = client.wait_sequence(job_id, on_progress=show)
            line.close()
            if job.status.value != "succeeded":
                detail = f": {job.error.detail}" if job.error else ""
                print(f"deformreg: sequence job {job_id} {job.status.value}{detail}", file=sys.stderr)
                return EXIT_ERROR
            client.download_sequence(job_id, "glb", glb)
            client.download_sequence(job_id, "json", doc)
        except ServiceError as exc:
            line.close()
            print(f"deformreg: {exc}", file=sys.stderr)
            return EXIT_ERROR
        except KeyboardInterrupt:
            line.close()
            if job_id is not None:
                try:
                    client.cancel_sequence(job_id)
                    print(f"cancelled sequence job {job_id}", file=sys.stderr)
                except ServiceError as exc:
                    print(f"could not cancel sequence job {job_id}: {exc}", file=sys.stderr)
            return 130
    frames_metrics = (job.metrics or {}).get("frames") or []
    means = [f.get("residual_mean") for f in frames_metrics if f.get("residual_mean") is not None]
    print(f"sequence job {job_id} succeeded: {len(frames_metrics)} frames, mean residual "
          f"{sum(means) / len(means) if means else float('nan'):.4g}; wrote {glb} (animated) and {doc}")
    print(f"view it at {args.server.rstrip('/')}{job.links.get('viewer', '')}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="deformreg")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    raise SystemExit(main())
