"""The `deformreg` command.

    deformreg register [SOURCE TARGET] [-o OUT.glb|.gltf|.ply|.obj] [--json OUT.json] [--params P.json]
                       [--landmarks F]
        register locally, no server; with no files, run the built-in demo
    deformreg serve [--host 127.0.0.1] [--port 8000]
    deformreg submit SOURCE TARGET --server URL [--params P.json] [--landmarks F] [--api-key K]
                     [--wait [--delete]] [-o OUT.glb] [--json OUT.json]
    deformreg openapi [-o openapi/openapi.json]
    deformreg docs [-o docs]           docs/parameters.md and docs/settings.md (reference_docs.py)
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from pydantic import ValidationError

EXIT_ERROR = 1
EXIT_USAGE = 2
DEMO_GLB = "deformreg-demo.glb"
DEMO_JSON = "deformreg-demo.json"


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    return args.run(args)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deformreg", description="Non-rigid 3D registration: CLI and service.")
    sub = p.add_subparsers(dest="command")

    reg = sub.add_parser("register", help="register SOURCE onto TARGET locally (no files: a built-in demo)")
    reg.add_argument("source", nargs="?", help="mesh or point cloud to deform (PLY, OBJ, OFF, STL, GLB, XYZ)")
    reg.add_argument("target", nargs="?", help="mesh or point cloud to deform onto")
    reg.add_argument("-o", "--output", help="the deformed source to write, as its extension says: .glb, .gltf, .ply "
                                            "or .obj (default: <source>-registered.glb)")
    reg.add_argument("--json", dest="json_out", help="result JSON to write (default: beside the GLB)")
    reg.add_argument("--params", help="JSON file of RegistrationParams fields")
    reg.add_argument("--landmarks", help="landmark file: 'source_index x y z' or 'source_index target_index' lines")
    reg.set_defaults(run=_cmd_register)

    srv = sub.add_parser("serve", help="run the HTTP service (settings from DEFORMREG_* variables)")
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=int, default=8000)
    srv.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    srv.set_defaults(run=_cmd_serve)

    sbm = sub.add_parser("submit", help="upload SOURCE and TARGET to a server and run a job there "
                                        "(with --sequence: frames, for a sequence job)")
    sbm.add_argument("inputs", nargs="+", metavar="FILE",
                     help="SOURCE TARGET; with --sequence, the frames in time order")
    sbm.add_argument("--sequence", action="store_true",
                     help="a sequence job: a template deformed into every frame (params: SequenceParams fields)")
    sbm.add_argument("--template", help="with --sequence: the template (default: the first frame)")
    sbm.add_argument("--urshape", action="store_true", help="with --sequence and no --template: build an urshape")
    sbm.add_argument("--frame-rate", type=float, default=10.0, help="with --sequence: the animation's frames/s")
    sbm.add_argument("--server", default=os.environ.get("DEFORMREG_SERVER", "http://127.0.0.1:8000"))
    sbm.add_argument("--params", help="JSON file of RegistrationParams (with --sequence: SequenceParams) fields")
    sbm.add_argument("--landmarks", help="landmark file (as for register)")
    sbm.add_argument("--api-key", default=os.environ.get("DEFORMREG_API_KEY"))
    sbm.add_argument("--wait", action="store_true", help="wait for the job, showing progress, then download")
    sbm.add_argument("-o", "--output", help="the result to download to (with --wait): .glb, .gltf, .ply or .obj "
                                            "(default: <source>-registered.glb); with --sequence the animated "
                                            ".glb (default: <first frame>-sequence.glb)")
    sbm.add_argument("--json", dest="json_out", help="result JSON to download to (with --wait)")
    sbm.add_argument("--fused-template", help="with --sequence --wait: download the fused template (.glb) here, "
                                              "when the job has one")
    sbm.add_argument("--template-mesh", help="with --sequence --wait: download the point-cloud template meshed "
                                             "(.glb) here, when the job has one")
    sbm.add_argument("--delete", action="store_true",
                     help="with --wait: delete the job and its results on the server once they are downloaded")
    sbm.set_defaults(run=_cmd_submit)

    oa = sub.add_parser("openapi", help="write the OpenAPI document of the service")
    oa.add_argument("-o", "--output", default="openapi/openapi.json")
    oa.set_defaults(run=_cmd_openapi)

    from . import sequence_cli
    sequence_cli.add_parser(sub)
    from . import reference_docs
    reference_docs.add_parser(sub)
    return p


def _fail(message: str, code: int = EXIT_ERROR) -> int:
    for line in str(message).splitlines() or [""]:
        print(f"deformreg: error: {line}", file=sys.stderr)
    return code


def _outputs(args: argparse.Namespace, source: str) -> tuple[Path, Path]:
    """The result geometry (-o, by its extension: inputs.OUTPUT_TYPES) and JSON (--json) paths, checked."""
    from .inputs import check_writable, output_type

    glb = Path(args.output) if args.output else Path(f"{Path(source).stem}-registered.glb")
    json_path = Path(args.json_out) if args.json_out else glb.with_suffix(".json")
    output_type(glb)
    output_type(json_path, "--json", (".json",))
    check_writable([glb, json_path])
    return glb, json_path


def _progress_callback(line):
    def report(p) -> None:
        line.update(p.stage_name, None if p.stage == "global" else p.iteration, p.energy, p.fraction)
    return report


# ---------------------------------------------------------------------- register
def _cmd_register(args: argparse.Namespace) -> int:
    import solver

    from .inputs import CliError, load_geometry, load_landmarks, read_params

    if args.source is None and args.target is None:
        return _run_demo(args)
    if args.source is None or args.target is None:
        return _fail("register needs both SOURCE and TARGET (or neither, for the demo)", EXIT_USAGE)
    try:
        source = load_geometry(args.source, "source")
        target = load_geometry(args.target, "target")
        landmarks = load_landmarks(args.landmarks, target) if args.landmarks else None
        params = read_params(args.params, solver.RegistrationParams)
        glb, json_path = _outputs(args, args.source)
    except CliError as exc:
        return _fail(str(exc), EXIT_USAGE)
    print(f"source: {source.kind}, {len(source.vertices)} vertices; "
          f"target: {target.kind}, {len(target.vertices)} vertices", file=sys.stderr)
    try:
        result, seconds = _register(source, target, params, landmarks)
    except solver.DeformregError as exc:
        return _fail(str(exc))
    note = _write_results(result, source.faces, glb, json_path, source.colors)
    print(f"wrote {glb}{note} and {json_path}")
    for line in summary_lines(result.metrics(), seconds, _diagonal(target.vertices)):
        print(line)
    return 0


def _register(source, target, params, landmarks):
    """(the result, its wall-clock seconds), with the progress line on stderr."""
    import solver

    from .terminal import ProgressLine

    line = ProgressLine()
    t0 = time.perf_counter()
    try:
        result = solver.register(source, target, params=params, landmarks=landmarks,
                                 progress=_progress_callback(line))
    finally:
        line.close()
    return result, time.perf_counter() - t0


def _write_results(result, faces, glb: Path, json_path: Path, colors=None) -> str:
    from ..exports import export
    from .inputs import write_geometry

    note = write_geometry(glb, result.vertices, faces, colors)  # the source's colors, unchanged
    export.write_result_json(json_path, result.vertices, result.target_points, result.weights, result.metrics())
    return note


def _diagonal(points) -> float:
    import numpy as np

    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0


STAGE_TIMES = ("prepare", "rigid", "graph", "deform", "global", "finalize")
"""The solve's phases in metrics["timings"], in order (its other keys break these down)."""


def summary_lines(m: dict, seconds: float | None, diagonal: float) -> list[str]:
    """What a pair registration did, every number with its unit: the time, the steps, the matched share,
    the residuals in the inputs' units and in % of the target's bounding-box diagonal."""
    timings = m.get("timings") or {}
    phases = ", ".join(f"{k} {timings[k]:.2f} s" for k in STAGE_TIMES if k in timings)
    when = f"solved in {seconds:.2f} s" if seconds is not None else "solved"
    steps = m.get("iterations")
    converged = ("converged: the last stiffness stage met the tolerance" if m.get("converged")
                 else "not converged: the last stiffness stage stopped at max_iterations")
    lines = [f"{when}{f' ({phases})' if phases else ''}: {steps} deformation iterations, {converged}"]
    matched = m.get("matched_fraction")
    if matched is not None:
        lines.append(f"matched {matched * 100:.1f} % of source points (weight > 0: a target point within the "
                     "distance and normal-angle limits; the residuals below are over these)")
    mean, p95 = m.get("residual_mean"), m.get("residual_p95")
    if mean is None:
        lines.append("distance to the target: n/a (no source point matched)")
    else:
        lines.append(f"distance to the target: mean {_num(mean)}{_share(mean, diagonal)}, "
                     f"p95 {_num(p95)}{_share(p95, diagonal)}; in source units (the target's bounding-box "
                     f"diagonal is {_num(diagonal)})")
    return lines


def _share(value: float | None, diagonal: float) -> str:
    return f" ({value / diagonal * 100:.2f} % of the diagonal)" if value is not None and diagonal > 0 else ""


def _run_demo(args: argparse.Namespace) -> int:
    import solver

    from . import demo
    from .inputs import CliError, check_writable, output_type, read_params

    problem = demo.make_problem()
    glb = Path(args.output) if args.output else Path(DEMO_GLB)
    json_path = Path(args.json_out) if args.json_out else (glb.with_suffix(".json") if args.output
                                                           else Path(DEMO_JSON))
    try:
        params = read_params(args.params, solver.RegistrationParams)
        output_type(glb)
        output_type(json_path, "--json", (".json",))
        check_writable([glb, json_path])
    except CliError as exc:
        return _fail(str(exc), EXIT_USAGE)
    print(f"demo: a bumpy bar ({len(problem.source.vertices)} vertices) registered onto the same bar bent along a "
          f"{demo.BEND_RADIUS:g}-radius arc; ground truth known", file=sys.stderr)
    source = solver.as_surface(problem.source, name="demo source")
    try:
        result, seconds = _register(source, solver.as_surface(problem.target, name="demo target"), params, None)
    except solver.DeformregError as exc:
        return _fail(str(exc))
    note = _write_results(result, source.faces, glb, json_path, source.colors)
    err = demo.error_report(problem, result.vertices)
    print(f"wrote {glb}{note} and {json_path}")
    for line in summary_lines(result.metrics(), seconds, err["diagonal"]):
        print(line)
    d = err["diagonal"]
    print(f"error against the known deformation: mean {err['mean']:.4g} ({err['mean'] / d * 100:.2f} % of the "
          f"diagonal), p95 {err['p95']:.4g} ({err['p95'] / d * 100:.2f} %), max {err['max']:.4g} "
          f"({err['max'] / d * 100:.2f} %); before registration: mean {err['initial_mean']:.4g} "
          f"({err['initial_mean'] / d * 100:.2f} %); in source units (the diagonal is {d:.4g})")
    return 0


def _num(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4g}"


# ------------------------------------------------------------------------- serve
def _cmd_serve(args: argparse.Namespace) -> int:
    from ..api.app import create_app
    from ..api.serving import run_server
    from ..settings import Settings

    try:
        settings = Settings()
    except ValidationError as exc:
        return _fail(f"invalid DEFORMREG_* settings:\n{exc}", EXIT_USAGE)
    from ..logs import configure

    configure(settings.log_format, args.log_level)
    json_logs = {"log_config": None} if settings.log_format == "json" else {}  # uvicorn's lines as JSON too
    run_server(create_app(settings), settings, host=args.host, port=args.port, log_level=args.log_level,
               **json_logs)
    return 0


# ------------------------------------------------------------------------ submit
def _cmd_submit(args: argparse.Namespace) -> int:
    import solver

    from ..client import Client, InvalidRequest, ServiceError, UnsupportedMediaType
    from .inputs import CliError, check_readable, load_geometry, load_landmarks, read_params_dict, validated_params
    from .terminal import ProgressLine

    if args.sequence:
        from . import sequence_cli
        return sequence_cli.submit(args)
    if len(args.inputs) != 2 or args.template or args.urshape or args.fused_template or args.template_mesh:
        return _fail("submit takes SOURCE and TARGET (--template, --urshape, --fused-template and --template-mesh "
                     "need --sequence)", EXIT_USAGE)
    if args.delete and not args.wait:
        return _fail("--delete deletes the job once its results are downloaded: it needs --wait", EXIT_USAGE)
    args.source, args.target = args.inputs
    try:
        check_readable(args.source, "source")
        check_readable(args.target, "target")
        landmarks = None
        if args.landmarks:
            indices, points = load_landmarks(args.landmarks, load_geometry(args.target, "target"))
            landmarks = {"source_indices": indices.tolist(), "target_points": points.tolist()}
        params = read_params_dict(args.params) if args.params else {}
        validated_params(params, solver.RegistrationParams, f"--params {args.params}")
        glb, json_path = _outputs(args, args.source) if args.wait else (None, None)  # before the uploads
    except CliError as exc:
        return _fail(str(exc), EXIT_USAGE)
    line = ProgressLine()
    job_id = None
    with Client(args.server, api_key=args.api_key) as client:
        try:
            uploaded = {}
            for what, path in (("source", args.source), ("target", args.target)):
                try:
                    uploaded[what] = client.upload(Path(path))
                except (InvalidRequest, UnsupportedMediaType) as exc:
                    return _fail(f"{what} file {path} is not a readable geometry: {exc.detail}", EXIT_USAGE)
            source, target = uploaded["source"], uploaded["target"]
            print(f"uploaded {args.source} ({source.kind}, {source.num_vertices} vertices) as {source.id}, "
                  f"{args.target} ({target.kind}, {target.num_vertices} vertices) as {target.id}",
                  file=sys.stderr)
            job = client.submit(source, target, params, landmarks)
            job_id = job.id
            print(f"job {job_id}: {job.status.value}", file=sys.stderr)
            if not args.wait:
                print(job_id)
                return 0
            job = client.wait(job_id, on_progress=lambda j: _show_job(line, j))
            line.close()
            if job.status.value != "succeeded":
                return _fail(f"job {job_id} {job.status.value}: {job.error.detail if job.error else ''}".rstrip(": "))
            note = _download_geometry(client, job_id, glb)
            client.download(job_id, "json", json_path)
            if args.delete:
                client.delete_job(job_id)
        except ServiceError as exc:
            line.close()
            return _fail(str(exc))
        except KeyboardInterrupt:
            line.close()
            if job_id is not None:
                try:
                    client.cancel(job_id)
                    print(f"cancelled job {job_id}", file=sys.stderr)
                except ServiceError as exc:
                    print(f"could not cancel job {job_id}: {exc}", file=sys.stderr)
            return 130
    seconds = (job.finished_at - job.started_at).total_seconds() if job.finished_at and job.started_at else None
    print(f"job {job_id} succeeded; wrote {glb}{note} and {json_path}")
    bounds = target.bounds
    diagonal = sum((hi - lo) ** 2 for lo, hi in zip(*bounds)) ** 0.5 if len(bounds) == 2 else 0.0
    for text in summary_lines(job.metrics or {}, seconds, diagonal):
        print(text)
    if args.delete:
        print(f"deleted job {job_id} and its results on the server", file=sys.stderr)
    else:
        print(f"view it at {args.server.rstrip('/')}{job.links.get('viewer', f'/viewer/jobs/{job_id}')}",
              file=sys.stderr)
    return 0


def _download_geometry(client, job_id: str, out: Path) -> str:
    """The job's result.glb as `out`, converted when -o names another type (inputs.OUTPUT_TYPES)."""
    if out.suffix.lower() == ".glb":
        client.download(job_id, "glb", out)
        return ""
    import solver

    from .inputs import write_geometry

    part = out.with_name(f".{out.name}.download.glb")
    try:
        client.download(job_id, "glb", part)
        result = solver.load_surface(part, file_type="glb", name="result")  # with its COLOR_0, when it has one
        return write_geometry(out, result.vertices, result.faces, result.colors)
    finally:
        part.unlink(missing_ok=True)


def _show_job(line, job) -> None:
    p = job.progress
    if p:
        name = p.stage_name or (f"{p.stage}, stiffness stage {p.stage_index + 1}/{p.num_stages}"
                                if p.stage == "deform" else p.stage)
        line.update(name, None if p.stage == "global" else p.iteration, p.energy, p.fraction)


# ----------------------------------------------------------------------- openapi
def _cmd_openapi(args: argparse.Namespace) -> int:
    from ..api.openapi_spec import openapi_text

    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(openapi_text())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
