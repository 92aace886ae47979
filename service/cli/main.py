"""The `deformreg` command.

    deformreg register [SOURCE TARGET] [-o OUT.glb] [--json OUT.json] [--params P.json] [--landmarks F]
        register locally, no server; with no files, run the built-in demo
    deformreg serve [--host 127.0.0.1] [--port 8000]
    deformreg submit SOURCE TARGET --server URL [--params P.json] [--landmarks F] [--api-key K]
                     [--wait] [-o OUT.glb] [--json OUT.json]
    deformreg openapi [-o openapi/openapi.json]
    deformreg docs [-o docs]           docs/parameters.md and docs/settings.md (reference_docs.py)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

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
    reg.add_argument("-o", "--output", help="GLB to write (default: <source>-registered.glb)")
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
    sbm.add_argument("-o", "--output", help="GLB to download to (with --wait; default: <source>-registered.glb, "
                                            "with --sequence <first frame>-sequence.glb)")
    sbm.add_argument("--json", dest="json_out", help="result JSON to download to (with --wait)")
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
    print(f"deformreg: error: {message}", file=sys.stderr)
    return code


def _outputs(args: argparse.Namespace, source: str) -> tuple[Path, Path]:
    glb = Path(args.output) if args.output else Path(f"{Path(source).stem}-registered.glb")
    return glb, Path(args.json_out) if args.json_out else glb.with_suffix(".json")


def _read_params(path: str | None):
    import solver

    if path is None:
        return solver.RegistrationParams()
    return solver.RegistrationParams.model_validate_json(Path(path).read_bytes())


def _progress_callback(line):
    def report(p) -> None:
        line.update(p.stage, p.stage_index, p.num_stages, p.iteration, p.energy, p.fraction)
    return report


# ---------------------------------------------------------------------- register
def _cmd_register(args: argparse.Namespace) -> int:
    import solver

    if args.source is None and args.target is None:
        return _run_demo(args)
    if args.source is None or args.target is None:
        return _fail("register needs both SOURCE and TARGET (or neither, for the demo)", EXIT_USAGE)
    try:
        params = _read_params(args.params)
        source = solver.load_surface(args.source, name="source")
        target = solver.load_surface(args.target, name="target")
        landmarks = solver.load_landmarks(args.landmarks, target) if args.landmarks else None
    except (OSError, ValidationError, solver.DeformregError) as exc:
        return _fail(str(exc), EXIT_USAGE)
    glb, json_path = _outputs(args, args.source)
    print(f"source: {source.kind}, {len(source.vertices)} vertices; "
          f"target: {target.kind}, {len(target.vertices)} vertices", file=sys.stderr)
    try:
        result = _register(source, target, params, landmarks)
    except solver.DeformregError as exc:
        return _fail(str(exc))
    _write_results(result, source.faces, glb, json_path)
    m = result.metrics()
    print(f"wrote {glb} and {json_path}: {m['iterations']} iterations, matched {m['matched_fraction']:.1%}, "
          f"mean residual {_num(m['residual_mean'])}")
    return 0


def _register(source, target, params, landmarks):
    import solver

    from .terminal import ProgressLine

    line = ProgressLine()
    try:
        return solver.register(source, target, params=params, landmarks=landmarks,
                               progress=_progress_callback(line))
    finally:
        line.close()


def _write_results(result, faces, glb: Path, json_path: Path) -> None:
    from ..exports import export

    export.write_glb(glb, result.vertices, faces)
    export.write_result_json(json_path, result.vertices, result.target_points, result.weights, result.metrics())


def _run_demo(args: argparse.Namespace) -> int:
    import solver

    from . import demo

    problem = demo.make_problem()
    try:
        params = _read_params(args.params)
    except (OSError, ValidationError) as exc:
        return _fail(str(exc), EXIT_USAGE)
    glb = Path(args.output) if args.output else Path(DEMO_GLB)
    json_path = Path(args.json_out) if args.json_out else (glb.with_suffix(".json") if args.output
                                                           else Path(DEMO_JSON))
    print(f"demo: a bumpy bar ({len(problem.source.vertices)} vertices) registered onto the same bar bent along a "
          f"{demo.BEND_RADIUS:g}-radius arc; ground truth known", file=sys.stderr)
    source = solver.as_surface(problem.source, name="demo source")
    try:
        result = _register(source, solver.as_surface(problem.target, name="demo target"), params, None)
    except solver.DeformregError as exc:
        return _fail(str(exc))
    _write_results(result, source.faces, glb, json_path)
    err = demo.error_report(problem, result.vertices)
    m = result.metrics()
    print(f"wrote {glb} and {json_path}")
    print(f"distance to the target surface: mean {_num(m['residual_mean'])}, p95 {_num(m['residual_p95'])}")
    print(f"error against the known deformation: mean {err['mean']:.4g} ({err['mean'] / err['diagonal']:.2%} of "
          f"the diagonal), p95 {err['p95']:.4g}, max {err['max']:.4g}; before registration: mean "
          f"{err['initial_mean']:.4g}")
    return 0


def _num(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4g}"


# ------------------------------------------------------------------------- serve
def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from ..api.app import create_app
    from ..settings import Settings

    try:
        settings = Settings()
    except ValidationError as exc:
        return _fail(f"invalid DEFORMREG_* settings:\n{exc}", EXIT_USAGE)
    from ..logs import configure

    configure(settings.log_format, args.log_level)
    json_logs = {"log_config": None} if settings.log_format == "json" else {}  # uvicorn's lines as JSON too
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level, **json_logs)
    return 0


# ------------------------------------------------------------------------ submit
def _cmd_submit(args: argparse.Namespace) -> int:
    import solver

    from ..client import Client, ServiceError
    from .terminal import ProgressLine

    if args.sequence:
        from . import sequence_cli
        return sequence_cli.submit(args)
    if len(args.inputs) != 2 or args.template or args.urshape:
        return _fail("submit takes SOURCE and TARGET (--template and --urshape need --sequence)", EXIT_USAGE)
    args.source, args.target = args.inputs
    try:
        params = json.loads(Path(args.params).read_text()) if args.params else {}
        landmarks = _landmarks_body(args.landmarks, args.target) if args.landmarks else None
    except (OSError, ValueError, solver.DeformregError) as exc:
        return _fail(str(exc), EXIT_USAGE)
    glb, json_path = _outputs(args, args.source)
    if args.wait:                                   # checked before the uploads and the solve
        from .sequence_cli import unwritable
        problem = unwritable([glb, json_path])
        if problem:
            return _fail(problem, EXIT_USAGE)
    line = ProgressLine()
    job_id = None
    with Client(args.server, api_key=args.api_key) as client:
        try:
            source = client.upload(Path(args.source))
            target = client.upload(Path(args.target))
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
            client.download(job_id, "glb", glb)
            client.download(job_id, "json", json_path)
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
    m = job.metrics or {}
    print(f"job {job_id} succeeded: {m.get('iterations')} iterations, mean residual "
          f"{_num(m.get('residual_mean'))}; wrote {glb} and {json_path}")
    print(f"view it at {args.server.rstrip('/')}{job.links.get('viewer', f'/viewer/jobs/{job_id}')}", file=sys.stderr)
    return 0


def _show_job(line, job) -> None:
    p = job.progress
    if p:
        line.update(p.stage, p.stage_index, p.num_stages, p.iteration, p.energy, p.fraction)


def _landmarks_body(path: str, target_path: str) -> dict[str, Any]:
    import solver

    target = solver.load_surface(target_path, name="target")
    indices, points = solver.load_landmarks(path, target)
    return {"source_indices": indices.tolist(), "target_points": points.tolist()}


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
