"""preview.png: a server-side picture of a result, coloured by residual, for reports and chat tools.

A small software rasterizer in numpy, no GPU and no image library:

1. View: orthographic, from the viewer's default direction (right, up, towards the viewer).
2. Triangles: every pixel centre in a triangle's bounding box is a candidate; barycentric
   coordinates (edge functions) keep those inside, and interpolate depth and residual. A
   point cloud is drawn as small square splats. The nearest candidate of each pixel wins
   (a z-buffer by sorting).
3. Colour: the residual (distance of a deformed vertex to its match) in % of the source
   diagonal, over a scale of 0 to a round number at or above the 95th percentile, through the
   viewer's colour map (viridis, viewer/src/colormap.js); rejected matches are grey. Shading is
   two-sided Lambert from the face normal. A colour bar with its two end values is drawn at
   the right, in a 3x5 pixel font.
4. PNG: 8-bit RGB, filter 0 on every row, zlib (RFC 2083).
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np

STOPS = np.array([
    [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530], [0.207, 0.372, 0.553],
    [0.164, 0.471, 0.558], [0.128, 0.567, 0.551], [0.135, 0.659, 0.518], [0.267, 0.749, 0.441],
    [0.478, 0.821, 0.318], [0.741, 0.873, 0.150], [0.993, 0.906, 0.144],
])
"""The viewer's colour stops (viewer/src/colormap.js); keep the two equal."""
REJECTED = np.array([0.62, 0.62, 0.62])
BACKGROUND = np.array([244, 245, 247], dtype=np.uint8)
VIEW_DIRECTION = np.array([0.35, 0.45, 1.0])
"""From the object towards the eye, as the viewer's first camera position."""
UP = np.array([0.0, 1.0, 0.0])
MARGIN = 0.08
"""Fraction of the image left empty around the shape."""
MAX_CANDIDATES = 1_000_000
"""Candidate pixels rasterized per batch (memory: about 200 bytes each)."""
MIN_SIZE, MAX_SIZE = 64, 2048
AMBIENT = 0.35


def colour_map(t: np.ndarray) -> np.ndarray:
    """t (N,) in [0, 1] -> RGB (N, 3) in [0, 1], piecewise linear through STOPS."""
    x = np.clip(np.nan_to_num(t), 0.0, 1.0) * (len(STOPS) - 1)
    i = np.minimum(np.floor(x).astype(np.int64), len(STOPS) - 2)
    f = (x - i)[:, None]
    return STOPS[i] + f * (STOPS[i + 1] - STOPS[i])


def nice_ceil(value: float) -> float:
    """1, 2 or 5 times a power of ten, at least `value` (as the viewer's niceCeil)."""
    if not value > 0:
        return 1.0
    p = 10.0 ** math.floor(math.log10(value))
    for m in (1, 2, 5, 10):
        if m * p >= value * (1 - 1e-9):
            return m * p
    return 10 * p


def residual_percent(vertices: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                     diagonal: float) -> tuple[np.ndarray, float]:
    """Per vertex residual in % of the diagonal (NaN where rejected), and the colour scale's top."""
    d = 100.0 * np.linalg.norm(vertices - target_points, axis=1) / max(diagonal, 1e-300)
    matched = weights > 0
    p95 = float(np.sort(d[matched])[min(matched.sum() - 1, int(0.95 * matched.sum()))]) if matched.any() else 0.0
    return np.where(matched, d, np.nan), nice_ceil(p95)


def render(vertices: np.ndarray, faces: np.ndarray | None, percent: np.ndarray, scale: float,
           width: int = 640, height: int = 480) -> np.ndarray:
    """vertices (N, 3), faces (F, 3) or None, percent (N,) (NaN: rejected) -> an RGB image (H, W, 3) uint8."""
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = BACKGROUND
    bar = max(10, width // 40)
    label_w = 4 * 2 * 7 + 6  # room for seven glyphs at twice their size
    plot_w = width - bar - label_w - 8
    screen, depth = _project(np.asarray(vertices, dtype=np.float64), plot_w, height)
    value = np.asarray(percent, dtype=np.float64) / scale
    rejected = np.isnan(value).astype(np.float64)
    value = np.nan_to_num(value)
    if faces is not None and len(faces):
        pid, colours = _triangles(screen, depth, value, rejected, np.asarray(faces, dtype=np.int64),
                                  np.asarray(vertices, dtype=np.float64), plot_w, height)
    else:
        pid, colours = _points(screen, depth, value, rejected, plot_w, height)
    flat = image[:, :plot_w].reshape(-1, 3).copy()
    flat[pid] = colours
    image[:, :plot_w] = flat.reshape(height, plot_w, 3)
    _colour_bar(image, plot_w + 4, bar, scale)
    return image


def _project(vertices: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic view fitted to (width, height): screen (N, 2) pixels, depth (N,) (larger is nearer)."""
    eye = VIEW_DIRECTION / np.linalg.norm(VIEW_DIRECTION)
    right = np.cross(UP, eye)
    right /= np.linalg.norm(right)
    up = np.cross(eye, right)
    centred = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2 if len(vertices) else vertices
    x, y, depth = centred @ right, centred @ up, centred @ eye
    span_x = np.ptp(x) if len(x) else 1.0
    span_y = np.ptp(y) if len(y) else 1.0
    s = (1 - 2 * MARGIN) * min(width / max(span_x, 1e-12), height / max(span_y, 1e-12))
    mid_x = (x.max() + x.min()) / 2 if len(x) else 0.0
    mid_y = (y.max() + y.min()) / 2 if len(y) else 0.0
    screen = np.column_stack([(x - mid_x) * s + width / 2, height / 2 - (y - mid_y) * s])
    return screen, depth


def _shade(value: np.ndarray, rejected: np.ndarray, light: np.ndarray) -> np.ndarray:
    rgb = colour_map(value) * (1 - rejected[:, None]) + REJECTED * rejected[:, None]
    return np.clip(255 * rgb * (AMBIENT + (1 - AMBIENT) * light[:, None]), 0, 255).astype(np.uint8)


def _nearest(pid: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Indices of the nearest candidate of each pixel."""
    order = np.lexsort((-depth, pid))
    _, first = np.unique(pid[order], return_index=True)
    return order[first]


def _triangles(screen, depth, value, rejected, faces, vertices, width, height):
    a, b, c = (screen[faces[:, k]] for k in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(area) > 1e-12
    faces, a, b, c, area = faces[keep], a[keep], b[keep], c[keep], area[keep]
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    light = np.abs(normals @ (VIEW_DIRECTION / np.linalg.norm(VIEW_DIRECTION)))
    lo = np.floor(np.minimum(np.minimum(a, b), c)).astype(np.int64)
    hi = np.ceil(np.maximum(np.maximum(a, b), c)).astype(np.int64)
    lo = np.clip(lo, 0, [width - 1, height - 1])
    hi = np.clip(hi, 0, [width, height])
    w, h = np.maximum(hi[:, 0] - lo[:, 0], 0), np.maximum(hi[:, 1] - lo[:, 1], 0)
    counts = w * h
    best_pid, best_depth, best_rgb = [], [], []
    start = 0
    while start < len(faces):  # batches of about MAX_CANDIDATES candidate pixels
        cum = np.cumsum(counts[start:])
        stop = start + max(1, int(np.searchsorted(cum, MAX_CANDIDATES)))
        idx = np.arange(start, min(stop, len(faces)))
        start = idx[-1] + 1
        n = counts[idx]
        if n.sum() == 0:
            continue
        tri = np.repeat(idx, n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = lo[tri, 0] + k % w[tri]
        py = lo[tri, 1] + k // w[tri]
        qx, qy = px + 0.5, py + 0.5
        ta, tb, tc = a[tri], b[tri], c[tri]
        l0 = ((tb[:, 0] - qx) * (tc[:, 1] - qy) - (tb[:, 1] - qy) * (tc[:, 0] - qx)) / area[tri]
        l1 = ((tc[:, 0] - qx) * (ta[:, 1] - qy) - (tc[:, 1] - qy) * (ta[:, 0] - qx)) / area[tri]
        l2 = 1 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        tri, px, py, l0, l1, l2 = tri[inside], px[inside], py[inside], l0[inside], l1[inside], l2[inside]
        f = faces[tri]
        bary = np.column_stack([l0, l1, l2])
        z = (depth[f] * bary).sum(axis=1)
        pid = py * width + px
        win = _nearest(pid, z)
        best_pid.append(pid[win])
        best_depth.append(z[win])
        best_rgb.append(_shade((value[f[win]] * bary[win]).sum(axis=1), (rejected[f[win]] * bary[win]).sum(axis=1),
                               light[tri[win]]))
    if not best_pid:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.uint8)
    pid, z, rgb = np.concatenate(best_pid), np.concatenate(best_depth), np.concatenate(best_rgb)
    win = _nearest(pid, z)
    return pid[win], rgb[win]


def _points(screen, depth, value, rejected, width, height, radius: int = 1):
    offsets = np.array([(dx, dy) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)])
    base = np.floor(screen).astype(np.int64)
    px = (base[:, None, 0] + offsets[None, :, 0]).ravel()
    py = (base[:, None, 1] + offsets[None, :, 1]).ravel()
    owner = np.repeat(np.arange(len(screen)), len(offsets))
    ok = (px >= 0) & (px < width) & (py >= 0) & (py < height)
    px, py, owner = px[ok], py[ok], owner[ok]
    pid = py * width + px
    win = _nearest(pid, depth[owner])
    return pid[win], _shade(value[owner[win]], rejected[owner[win]], np.ones(len(win)))


# ------------------------------------------------------------------ colour bar and labels
_FONT = {  # 3x5 glyphs, rows top to bottom, bit 2 is the left column
    "0": (7, 5, 5, 5, 7), "1": (2, 6, 2, 2, 7), "2": (7, 1, 7, 4, 7), "3": (7, 1, 7, 1, 7),
    "4": (5, 5, 7, 1, 1), "5": (7, 4, 7, 1, 7), "6": (7, 4, 7, 5, 7), "7": (7, 1, 1, 1, 1),
    "8": (7, 5, 7, 5, 7), "9": (7, 5, 7, 1, 7), ".": (0, 0, 0, 0, 2), "%": (5, 1, 2, 4, 5),
    "e": (0, 7, 7, 4, 7), "-": (0, 0, 7, 0, 0), ">": (4, 2, 1, 2, 4), "=": (0, 7, 0, 7, 0), " ": (0,) * 5,
}


def _text(image: np.ndarray, x: int, y: int, text: str, zoom: int = 2) -> None:
    for ch in text:
        for row, bits in enumerate(_FONT.get(ch, _FONT[" "])):
            for col in range(3):
                if bits & (4 >> col):
                    y0, x0 = y + row * zoom, x + col * zoom
                    image[max(y0, 0):y0 + zoom, max(x0, 0):x0 + zoom] = (40, 40, 40)
        x += 4 * zoom


def _colour_bar(image: np.ndarray, x: int, bar: int, scale: float) -> None:
    height = image.shape[0]
    top, bottom = int(height * MARGIN), int(height * (1 - MARGIN))
    t = np.linspace(1, 0, max(bottom - top, 1))
    image[top:bottom, x:x + bar] = (255 * colour_map(t))[:, None, :].astype(np.uint8)
    _text(image, x + bar + 3, top, f">={scale:g}%")
    _text(image, x + bar + 3, bottom - 10, "0%")


# --------------------------------------------------------------------------------- PNG
def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 image as PNG: 8-bit RGB, no interlace, filter 0."""
    height, width, _ = image.shape
    raw = np.concatenate([np.zeros((height, 1), dtype=np.uint8), image.reshape(height, -1)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + chunk(b"IEND", b""))


# ----------------------------------------------------------------------- a job's result
def job_preview(result_glb: str, result_json: str, diagonal: float, width: int, height: int) -> bytes:
    """The PNG of a finished job from its result files (runs in a child process)."""
    import trimesh

    scene = trimesh.load(result_glb, file_type="glb", process=False, maintain_order=True)
    geometry = next(iter(scene.geometry.values())) if isinstance(scene, trimesh.Scene) else scene
    faces = getattr(geometry, "faces", None)
    doc = json.loads(Path(result_json).read_bytes())
    vertices = np.asarray(doc["vertices"], dtype=np.float64).reshape(-1, 3)
    target = np.asarray(doc["correspondences"]["target_points"], dtype=np.float64).reshape(-1, 3)
    weights = np.asarray(doc["correspondences"]["weights"], dtype=np.float64)
    if not diagonal > 0 and len(vertices):  # the source was deleted: the result's own diagonal
        diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    percent, scale = residual_percent(vertices, target, weights, diagonal)
    return png_bytes(render(vertices, faces, percent, scale, width, height))
