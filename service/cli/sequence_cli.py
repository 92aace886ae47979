"""`deformreg register-sequence`: a sequence registered locally, no server; and `deformreg submit
--sequence`, the same on a server (a sequence job).

    deformreg register-sequence FRAME [FRAME ...] [--template T] [--urshape] [--params P.json]
                                [-o OUT.json] [--glb OUT.glb] [--frame-rate F] [--npz OUT.npz] [--threads N]
                                [--fused-template OUT.glb|.gltf|.ply|.obj|.json]
                                [--template-mesh OUT.glb|.gltf|.ply|.obj|.json]

Frames are registered in the order given (sort your file names). Without --template the first frame is
the template (or, with --urshape, an urshape built from all frames). OUT.json is the service's result.json
(service.exports.export.sequence_json_bytes): the template (and an urshape's origin of every point), per frame the
deformed template vertices (template order), the correspondences (target points, weights) and the metrics,
plus the node trajectories; --glb writes the animated GLB (a morph target per frame; a point-cloud template's
mesh as a second node, animated alike), --npz the arrays
compactly, --fused-template the fused template (the template refitted to all frames, in its own pose and vertex
order; made without --template on noisy frames, SequenceParams.fuse_template) as its extension says; a .json holds
{"vertices", "faces" (null for points)}. Without one (metrics.fused_template false) that file is not written and
stderr says so. --template-mesh writes the point-cloud template meshed (SequenceParams.mesh_template: without
--template, through the fused template's points when fused) the same way, in the template's pose; a .glb is
animated like --glb's (a morph target per frame).
"""
from __future__ import annotations

import argparse
import sys
import time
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
    p.add_argument("--glb", help="also write the animated GLB (the template, a morph target per frame; a point-cloud "
                                  "template's mesh as a second node) here")
    p.add_argument("--frame-rate", type=float, default=10.0, help="the GLB animation's frames per second")
    p.add_argument("--npz", help="also write the arrays to this .npz")
    p.add_argument("--fused-template", help="also write the fused template (the template refitted to all frames, "
                                            "when it was: no --template, noisy frames) here, as its extension "
                                            "says: .glb, .gltf, .ply, .obj or .json")
    p.add_argument("--template-mesh", help="also write the point-cloud template meshed (without --template: frame "
                                           "0's points or the urshape, fused when the frames are noisy) here, as "
                                           "its extension says: .glb, .gltf, .ply, .obj or .json")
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
    print(f"deformreg: error: --frame-rate must be in [{MIN_FRAME_RATE:g}, {MAX_FRAME_RATE:g}]", file=sys.stderr)
    return True


def run(args: argparse.Namespace) -> int:
    import numpy as np

    import solver
    from solver import DeformregError

    from ..exports.export import (
        json_safe,
        layer_glb_bytes,
        sequence_glb_bytes,
        sequence_json_bytes,
        template_colors,
        template_mesh_layer,
    )

    if args.urshape and args.template:
        print("deformreg: error: --urshape builds the template from the frames: drop --template or --urshape",
              file=sys.stderr)
        return EXIT_USAGE
    if _bad_frame_rate(args.frame_rate):
        return EXIT_USAGE
    if args.threads is not None and args.threads < 1:
        print("deformreg: error: --threads must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    from .inputs import CliError, check_writable, load_geometry, output_type, read_params
    try:
        output_type(args.output, "-o", (".json",))
        if args.glb:
            output_type(args.glb, "--glb", (".glb",))
        if args.npz:
            output_type(args.npz, "--npz", (".npz",))
        if args.fused_template:
            output_type(args.fused_template, "--fused-template", FUSED_TEMPLATE_TYPES)
        if args.template_mesh:
            output_type(args.template_mesh, "--template-mesh", FUSED_TEMPLATE_TYPES)
        check_writable([args.output, args.glb, args.npz, args.fused_template, args.template_mesh])
        params = read_params(args.params, solver.SequenceParams)
        if args.urshape:
            params = params.model_copy(update={"urshape": True})
        if params.urshape and args.template:
            raise CliError("urshape builds the template from the frames: drop --template or urshape")
        template = load_geometry(args.template, "template") if args.template else None
        frames = [load_geometry(f, "frame") for f in args.frames]
    except CliError as exc:
        for text in exc.lines:
            print(f"deformreg: error: {text}", file=sys.stderr)
        return EXIT_USAGE

    from .terminal import ProgressLine
    line = ProgressLine()      # redrawn on a terminal, a line per stage as it ends in a log

    def progress(p) -> None:
        line.update(p.stage_name, p.iteration, p.energy, p.fraction)

    t0 = time.perf_counter()
    try:
        result = solver.register_sequence(template, frames, params, progress=progress, threads=args.threads)
    except DeformregError as exc:
        line.close()
        print(f"deformreg: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        line.close()
        print("deformreg: error: interrupted", file=sys.stderr)
        return 130
    line.close()
    try:
        metrics = json_safe(result.metrics())                                          # NaN -> null
        Path(args.output).write_bytes(sequence_json_bytes(result, metrics))
        written = [args.output]
        colors = (template_colors(result, template, frames)
                  if args.glb or args.fused_template or args.template_mesh else None)     # the outputs' colors
        mesh = template_mesh_layer(result, colors) if args.glb or args.template_mesh else None
        if args.glb:
            Path(args.glb).write_bytes(sequence_glb_bytes(result, args.frame_rate, colors, mesh))
            written.append(args.glb)
        if args.npz:
            np.savez_compressed(args.npz, vertices=np.stack([f.vertices for f in result.frames]),
                                target_points=np.stack([f.target_points for f in result.frames]),
                                weights=np.stack([f.weights for f in result.frames]),
                                node_trajectories=result.node_trajectories,
                                template_vertices=result.template_vertices)
            written.append(args.npz)
        if args.fused_template:
            if result.fused_template is None:
                print(f"deformreg: no fused template (metrics.fused_template is false: a template was given, or "
                      f"the frames are clean); {args.fused_template} not written", file=sys.stderr)
            else:
                note = write_template_geometry(Path(args.fused_template), result.fused_template,
                                               result.template_faces, colors)
                written.append(args.fused_template + note)
        if args.template_mesh:
            if mesh is None:
                print(f"deformreg: {no_template_mesh(metrics['template_mesh'])}; {args.template_mesh} not written",
                      file=sys.stderr)
            elif Path(args.template_mesh).suffix.lower() == ".glb":       # animated, as the service serves it
                Path(args.template_mesh).write_bytes(layer_glb_bytes(mesh, args.frame_rate))
                written.append(args.template_mesh + " (animated)")
            else:
                note = write_template_geometry(Path(args.template_mesh), mesh.base, mesh.faces, mesh.colors)
                written.append(args.template_mesh + note)
    except OSError as exc:
        print(f"deformreg: error: could not write the result: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print("wrote " + ", ".join(written))
    print(sequence_summary(metrics.get("frames") or [], time.perf_counter() - t0,
                           _diagonal(frames[0].vertices)))
    return 0


FUSED_TEMPLATE_TYPES = (".glb", ".gltf", ".ply", ".obj", ".json")


def write_template_geometry(path: Path, vertices, faces, colors=None) -> str:
    """Write a sequence result's fused template or template mesh, vertices (V, 3) and faces (F, 3) or None, as
    `path`'s extension says (FUSED_TEMPLATE_TYPES): a geometry (inputs.write_geometry: a mesh, or points without
    faces; `colors` (V, 3) or None), or a .json of {"vertices", "faces" (null for points)}. Returns write_geometry's
    note ('' for JSON)."""
    import json

    import numpy as np

    from ..files.atomic import atomic_write_bytes
    from .inputs import write_geometry

    if path.suffix.lower() != ".json":
        return write_geometry(path, vertices, faces, colors)
    doc = {"vertices": np.asarray(vertices, dtype=np.float64).tolist(),
           "faces": None if faces is None or not len(faces) else np.asarray(faces, dtype=np.int64).tolist()}
    atomic_write_bytes(path, json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8"))
    return ""


def sequence_stage_name(stage: str, frame: int, num_frames: int) -> str:
    """A sequence solve's stage in words, counted from 1, from its stage and frame alone (solver.SequenceProgress's
    stage_name without the first frame's pair stage and the refinement's pass budget: for a server that sends no
    stage_name)."""
    import solver

    return solver.SequenceProgress(stage, frame, num_frames, 0, float("nan"), 0.0).stage_name


def sequence_summary(frames_metrics: list[dict], seconds: float | None, diagonal: float) -> str:
    """Frames, time and the mean residual over the frames, in source units and in % of frame 1's diagonal."""
    means = [f["residual_mean"] for f in frames_metrics if f.get("residual_mean") is not None]
    when = f" in {seconds:.2f} s" if seconds is not None else ""
    if not means:
        return f"{len(frames_metrics)} frames{when}; distance to the frames: n/a (no template point matched)"
    mean = sum(means) / len(means)
    share = f" ({mean / diagonal * 100:.2f} % of frame 1's bounding-box diagonal)" if diagonal > 0 else ""
    return (f"{len(frames_metrics)} frames{when}; distance to the frames (matched points, mean over the frames): "
            f"{mean:.4g}{share}, in source units")


def _diagonal(points) -> float:
    import numpy as np

    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0


def submit(args: argparse.Namespace) -> int:
    """`deformreg submit --sequence FRAME ... [--template T] [--urshape] [--wait]`: a sequence job on a server."""
    import solver

    from ..client import Client, InvalidRequest, ServiceError, UnsupportedMediaType
    from .inputs import CliError, check_readable, check_writable, output_type, read_params_dict, validated_params
    from .terminal import ProgressLine

    if args.urshape and args.template:
        print("deformreg: error: --urshape builds the template from the frames: drop --template or --urshape",
              file=sys.stderr)
        return EXIT_USAGE
    if args.landmarks:
        print("deformreg: error: --landmarks is for registration jobs; sequence jobs take landmarks in the API "
              "(POST /v1/sequence-jobs)", file=sys.stderr)
        return EXIT_USAGE
    if args.delete and not args.wait:
        print("deformreg: error: --delete deletes the job once its results are downloaded: it needs --wait",
              file=sys.stderr)
        return EXIT_USAGE
    if _bad_frame_rate(args.frame_rate):
        return EXIT_USAGE
    stem = Path(args.inputs[0]).stem
    glb = Path(args.output or f"{stem}-sequence.glb")
    doc = Path(args.json_out or glb.with_suffix(".json"))
    try:
        if args.template:
            check_readable(args.template, "template")
        for f in args.inputs:
            check_readable(f, "frame")
        params = read_params_dict(args.params) if args.params else {}
        validated_params({**params, **({"urshape": True} if args.urshape else {})}, solver.SequenceParams,
                         f"--params {args.params}")
        if args.fused_template and not args.wait:
            raise CliError("--fused-template downloads the fused template once the job is done: it needs --wait")
        if args.template_mesh and not args.wait:
            raise CliError("--template-mesh downloads the template mesh once the job is done: it needs --wait")
        if args.wait:                                           # checked before the uploads and the solve
            output_type(glb, "-o", (".glb",))
            output_type(doc, "--json", (".json",))
            if args.fused_template:
                output_type(args.fused_template, "--fused-template", (".glb",))
            if args.template_mesh:
                output_type(args.template_mesh, "--template-mesh", (".glb",))
            check_writable([glb, doc, args.fused_template, args.template_mesh])
    except CliError as exc:
        for text in exc.lines:
            print(f"deformreg: error: {text}", file=sys.stderr)
        return EXIT_USAGE
    if args.urshape:
        params["urshape"] = True
    line = ProgressLine()
    job_id = None
    with Client(args.server, api_key=args.api_key) as client:
        try:
            uploads = {}
            for what, path in ([("template", args.template)] if args.template else []) + [
                    ("frame", f) for f in dict.fromkeys(args.inputs)]:
                try:
                    uploads[path] = client.upload(Path(path))
                except (InvalidRequest, UnsupportedMediaType) as exc:
                    print(f"deformreg: error: {what} file {path} is not a readable geometry: {exc.detail}",
                          file=sys.stderr)
                    return EXIT_USAGE
            template = uploads[args.template] if args.template else None
            frames = [uploads[f] for f in args.inputs]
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
                    frame = p.refine_pass if p.stage == "refine" and p.refine_pass is not None else (
                        p.frames_done - 1 if p.stage == "track" else 0)
                    line.update(p.stage_name or sequence_stage_name(p.stage, frame, p.num_frames), p.iteration,
                                p.energy, p.fraction)

            job = client.wait_sequence(job_id, on_progress=show)
            line.close()
            if job.status.value != "succeeded":
                detail = f": {job.error.detail}" if job.error else ""
                print(f"deformreg: error: sequence job {job_id} {job.status.value}{detail}", file=sys.stderr)
                return EXIT_ERROR
            client.download_sequence(job_id, "glb", glb)
            client.download_sequence(job_id, "json", doc)
            metrics = job.metrics or {}
            fused = _download_if(job.id, bool(metrics.get("fused_template")), args.fused_template,
                                 client.download_fused_template, "no fused template (metrics.fused_template is false: "
                                 "a template was given, or the frames are clean)")
            mesh = _download_if(job.id, bool((metrics.get("template_mesh") or {}).get("faces")), args.template_mesh,
                                client.download_template_mesh, no_template_mesh(metrics.get("template_mesh")))
            if args.delete:
                client.delete_sequence_job(job_id)
        except ServiceError as exc:
            line.close()
            print(f"deformreg: error: {exc}", file=sys.stderr)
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
    seconds = (job.finished_at - job.started_at).total_seconds() if job.finished_at and job.started_at else None
    bounds = frames[0].bounds
    diagonal = sum((hi - lo) ** 2 for lo, hi in zip(*bounds)) ** 0.5 if len(bounds) == 2 else 0.0
    extra = [f"{fused} (the fused template)"] * bool(fused) + [f"{mesh} (the template mesh)"] * bool(mesh)
    parts = [f"{glb} (animated)", str(doc)] + extra
    written = ", ".join(parts[:-1]) + f" and {parts[-1]}"
    print(f"sequence job {job_id} succeeded; wrote {written}")
    print(sequence_summary((job.metrics or {}).get("frames") or [], seconds, diagonal))
    if args.delete:
        print(f"deleted sequence job {job_id} and its results on the server", file=sys.stderr)
    else:
        print(f"view it at {args.server.rstrip('/')}{job.links.get('viewer', '')}", file=sys.stderr)
    return 0


def _download_if(job_id: str, available: bool, out: str | None, download, missing: str):
    """download(job_id, out) when `out` is asked for and the job has the file (`available`): its path; else None,
    saying `missing` on stderr when it was asked for."""
    if not out:
        return None
    if available:
        return download(job_id, out)
    print(f"deformreg: {missing}; {out} not written", file=sys.stderr)
    return None


def no_template_mesh(report: dict | None) -> str:
    """Why a sequence result has no template mesh, from its metrics.template_mesh (None, or {"error"})."""
    if report and report.get("error"):
        return f"no template mesh (the template's points gave none: {report['error']})"
    return ("no template mesh (metrics.template_mesh is null: mesh_template 'auto' meshes a point-cloud template "
            "made from the frames, 'on' also a given one; a mesh template is not meshed again)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="deformreg")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    raise SystemExit(main())
