"""What the CLI commands read and write, checked before any solve, with one error style that names the input:

    source file not found: foo.ply
    target file bar.obj is not a readable geometry: could not parse the OBJ file (...)
    landmarks file not found: lm.txt
    --params p.json: invalid JSON at line 3 column 5: Expecting ',' delimiter
    --params p.json: unknown parameter 'stifness_end' (did you mean 'stiffness_end'?); valid fields: ...
    --params p.json: stiffness_end: Input should be greater than 0 (got -1)
    -o result.stl: unsupported output type '.stl'; supported: .glb, .gltf, .ply, .obj

Every check raises CliError (its lines are printed as `deformreg: error: <line>`); the commands turn it into
their exit code.
"""
from __future__ import annotations

import difflib
import json
import os
from pathlib import Path
from typing import Any

OUTPUT_TYPES = (".glb", ".gltf", ".ply", ".obj")
"""What -o writes, by the file's extension."""


class CliError(Exception):
    """A bad input or output of a command: `lines` say what and where (one problem a line)."""

    def __init__(self, *lines: str):
        super().__init__("\n".join(lines))
        self.lines = lines


def check_readable(path: str | Path, what: str) -> Path:
    """The path of an input file that exists and can be read; CliError naming `what` otherwise."""
    p = Path(path)
    if not p.exists():
        raise CliError(f"{what} file not found: {path}")
    if p.is_dir():
        raise CliError(f"{what} file {path} is a folder, not a file")
    if not os.access(p, os.R_OK):
        raise CliError(f"{what} file {path} is not readable: permission denied")
    return p


def load_geometry(path: str | Path, what: str):
    """solver.load_surface of an input file (`what`: "source", "target", "template", "frame 3")."""
    import solver

    check_readable(path, what)
    try:
        return solver.load_surface(path, name=what)
    except (OSError, ValueError, solver.DeformregError) as exc:
        raise CliError(f"{what} file {path} is not a readable geometry: {_without_prefix(exc, what)}") from None


def load_landmarks(path: str | Path, target):
    """solver.load_landmarks of a landmarks file: (source indices, target points)."""
    import solver

    check_readable(path, "landmarks")
    try:
        return solver.load_landmarks(path, target)
    except (OSError, ValueError, solver.DeformregError) as exc:
        detail = _without_prefix(exc, f"landmark file {path}")
        raise CliError(f"landmarks file {path} is not a usable landmark table: {detail}") from None


def _without_prefix(exc: Exception, prefix: str) -> str:
    text = str(exc.strerror if isinstance(exc, OSError) and exc.strerror else exc)
    return text[len(prefix) + 2:] if text.startswith(prefix + ": ") else text


# ------------------------------------------------------------------------- params
def read_params_dict(path: str | Path) -> dict[str, Any]:
    """The JSON object of a --params file (not validated)."""
    check_readable(path, "params")
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CliError(f"--params {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise CliError(f"params file {path} is not readable: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"--params {path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise CliError(f"--params {path}: expected a JSON object of parameters, got {_json_type(data)}")
    return data


def read_params(path: str | Path | None, model):
    """The --params file validated as `model` (solver.RegistrationParams or solver.SequenceParams); the model's
    defaults without a file."""
    if path is None:
        return model()
    return validated_params(read_params_dict(path), model, f"--params {path}")


def validated_params(data: dict[str, Any], model, where: str):
    """`data` as `model`: unknown names with their closest valid ones, then one line per invalid value."""
    from pydantic import ValidationError

    unknown = _unknown_fields(data, model)
    if unknown:
        raise CliError(*(f"{where}: {line}" for line in unknown))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise CliError(*(f"{where}: {line}" for line in validation_lines(exc))) from None


def _unknown_fields(data: dict[str, Any], model) -> list[str]:
    import solver

    fields = list(model.model_fields)
    nested = model is solver.SequenceParams
    inner = list(solver.RegistrationParams.model_fields)
    lines = []
    for key in data:
        if key in fields:
            continue
        candidates = fields + ([f"registration.{f}" for f in inner] if nested else [])
        if nested and key in inner:
            close = [f"registration.{key}"]
        else:
            close = difflib.get_close_matches(key, candidates, n=1, cutoff=0.6)
        lines.append(_unknown_line(key, close, fields))
    if nested and isinstance(data.get("registration"), dict):
        for key in data["registration"]:
            if key not in inner:
                close = difflib.get_close_matches(key, inner, n=1, cutoff=0.6)
                lines.append(_unknown_line(f"registration.{key}", [f"registration.{c}" for c in close], inner,
                                           " of registration"))
    return lines


def _unknown_line(name: str, close: list[str], fields: list[str], of: str = "") -> str:
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return f"unknown parameter '{name}'{hint}; valid fields{of}: {', '.join(fields)}"


def validation_lines(exc) -> list[str]:
    """A pydantic ValidationError as one 'field: message (got value)' line per error."""
    lines = []
    for err in exc.errors(include_url=False):
        field = ".".join(str(part) for part in err.get("loc", ()))
        message = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        got = ""
        if "input" in err and err.get("type") not in ("missing", "model_type") and not isinstance(err["input"], dict):
            got = f" (got {json.dumps(err['input']) if _jsonable(err['input']) else repr(err['input'])})"
        lines.append(f"{field}: {message}{got}" if field else f"{message}{got}")
    return lines


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False


def _json_type(value: Any) -> str:
    return {list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number" if isinstance(value, (int, float)) else type(value).__name__)


# ------------------------------------------------------------------------ outputs
def output_type(path: str | Path, option: str = "-o", supported: tuple[str, ...] = OUTPUT_TYPES) -> str:
    """The output's type by its extension ('.glb', ...); CliError listing the supported ones otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix not in supported:
        what = f"'{Path(path).suffix}'" if Path(path).suffix else "(none)"
        raise CliError(f"{option} {path}: unsupported output type {what}; supported: {', '.join(supported)}")
    return suffix


def check_writable(paths) -> None:
    """Each output path's folder exists and the path is not a folder (checked before a long solve)."""
    for path in paths:
        if path is None:
            continue
        parent = Path(path).resolve().parent
        if not parent.is_dir():
            raise CliError(f"{path}: the folder {parent} does not exist")
        if Path(path).is_dir():
            raise CliError(f"{path} is a folder")


def write_geometry(path: Path, vertices, faces, colors=None) -> str:
    """Write the deformed source in the format of `path`'s extension (output_type), with `colors` (N, 3) sRGB in
    [0, 1] when given (GLB: float COLOR_0; glTF: 8-bit COLOR_0, both linear as glTF requires; PLY and OBJ: 8-bit
    vertex colors). Returns a note for the summary ('' or why the file holds less than the result, e.g. an OBJ
    point cloud: vertices only)."""
    import numpy as np
    import trimesh

    from ..exports import export
    from ..files.atomic import atomic_write_bytes

    kind = output_type(path)
    if kind == ".glb":
        export.write_glb(path, vertices, faces, colors)
        return ""
    vertices = np.asarray(vertices, dtype=np.float64)
    mesh = faces is not None and len(faces) > 0
    geometry = (trimesh.Trimesh(vertices, np.asarray(faces, dtype=np.int64), process=False, validate=False)
                if mesh else trimesh.PointCloud(vertices))
    if colors is not None:
        from solver.colors import srgb_to_linear

        values = srgb_to_linear(colors) if kind == ".gltf" else np.asarray(colors, dtype=np.float64)
        geometry.visual.vertex_colors = np.round(np.clip(values, 0.0, 1.0) * 255).astype(np.uint8)
    if kind == ".gltf":
        scene = trimesh.Scene()
        scene.add_geometry(geometry, geom_name="deformed_source", node_name="deformed_source")
        files = trimesh.exchange.gltf.export_gltf(scene, include_normals=False, embed_buffers=True)
        data = files["model.gltf"]
    elif kind == ".ply":
        data = trimesh.exchange.ply.export_ply(geometry, encoding="binary", include_attributes=False)
    else:
        rgb = [""] * len(vertices) if colors is None else [
            f" {r:.6g} {g:.6g} {b:.6g}" for r, g, b in geometry.visual.vertex_colors[:, :3] / 255.0]
        data = geometry.export(file_type="obj", include_normals=False) if mesh else (
            "".join(f"v {x:.17g} {y:.17g} {z:.17g}{c}\n" for (x, y, z), c in zip(vertices, rgb)))
    atomic_write_bytes(Path(path), data if isinstance(data, bytes) else data.encode())
    return "" if mesh or kind != ".obj" else " (a point cloud: vertices only)"
