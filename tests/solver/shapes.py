"""Synthetic shapes and deformations with exact ground truth, generated in code."""
from __future__ import annotations

import numpy as np
import trimesh


def bumpy_bar(subdivisions: int = 4, bumps: int = 30, seed: int = 7) -> trimesh.Trimesh:
    """An elongated ellipsoid (4 x 1 x 1) covered in random bumps, so no part of it is symmetric
    and the true correspondence is the only good one."""
    m = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    centres = m.vertices[rng.choice(len(m.vertices), bumps, replace=False)]
    height = rng.uniform(0.1, 0.25, bumps) * rng.choice([-1, 1], bumps)
    d2 = ((m.vertices[:, None, :] - centres[None]) ** 2).sum(-1)
    radial = 1 + np.exp(-d2 / (2 * 0.18**2)) @ height
    v = m.vertices * radial[:, None] * [2.0, 0.5, 0.5]
    return trimesh.Trimesh(v, m.faces, process=False)


def bend(v: np.ndarray, angle: float = 1.0) -> np.ndarray:
    """Bend along x about the z axis by `angle` radians over the length (the centre line keeps its length)."""
    x = v[:, 0]
    length = x.max() - x.min()
    theta = angle * (x - x.min()) / length - angle / 2
    radius = length / angle
    r = radius + v[:, 1]
    return np.stack([r * np.sin(theta), r * np.cos(theta) - radius, v[:, 2]], axis=1)


def twist(v: np.ndarray, angle: float = 1.2) -> np.ndarray:
    """Twist about the x axis, by `angle` radians end to end."""
    x = v[:, 0]
    theta = angle * (x - x.min()) / (x.max() - x.min()) - angle / 2
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([x, c * v[:, 1] - s * v[:, 2], s * v[:, 1] + c * v[:, 2]], axis=1)


def smooth_warp(v: np.ndarray, amplitude: float = 0.08, seed: int = 3) -> np.ndarray:
    """A smooth random displacement field: Gaussian RBFs at 6 centres, amplitude x diagonal."""
    rng = np.random.default_rng(seed)
    diag = np.linalg.norm(v.max(0) - v.min(0))
    centres = v[rng.choice(len(v), 6, replace=False)]
    coeff = rng.normal(size=(6, 3)) * amplitude * diag
    width = 0.35 * diag
    d2 = ((v[:, None, :] - centres[None]) ** 2).sum(-1)
    return v + np.exp(-d2 / (2 * width**2)) @ coeff


def resample(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> np.ndarray:
    """Points sampled uniformly on the surface (a different sampling than the vertices)."""
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts)


def add_noise(points: np.ndarray, fraction: float = 0.005, seed: int = 1) -> np.ndarray:
    diag = np.linalg.norm(points.max(0) - points.min(0))
    return points + np.random.default_rng(seed).normal(scale=fraction * diag, size=points.shape)


def add_outliers(points: np.ndarray, fraction: float = 0.1, seed: int = 2) -> np.ndarray:
    """Append uniformly random points in the (10% enlarged) bounding box."""
    rng = np.random.default_rng(seed)
    lo, hi = points.min(0), points.max(0)
    pad = 0.1 * (hi - lo)
    extra = rng.uniform(lo - pad, hi + pad, size=(int(fraction * len(points)), 3))
    return np.vstack([points, extra])


def crop(mesh: trimesh.Trimesh, keep_fraction: float = 0.7, axis: int = 0) -> trimesh.Trimesh:
    """Keep the faces whose centroid lies in the lowest keep_fraction along `axis`."""
    c = mesh.triangles_center[:, axis]
    cut = np.quantile(c, keep_fraction)
    sub = mesh.submesh([np.flatnonzero(c <= cut)], append=True, repair=False)
    return trimesh.Trimesh(sub.vertices, sub.faces, process=False)


def error_percent(result_vertices: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N,) distance to the true positions in % of the true shape's bounding-box diagonal."""
    diag = np.linalg.norm(truth.max(0) - truth.min(0))
    return np.linalg.norm(result_vertices - truth, axis=1) / diag * 100



def legged_body(swing: float = 0.0, max_edge: float = 0.1) -> trimesh.Trimesh:
    """A box body (0.4 x 0.3 x 1.4) with two legs (cylinders of length 1, separate closed meshes touching its
    underside): leg A front-left (x < 0, z > 0), leg B back-right. The legs swing about their tops by +swing
    and -swing radians about x; at 0.75 each foot ends beside where the other foot was, the case where
    closest-point matching puts each leg on the other. The same vertices for every swing (the truth is the
    identity; the subdivision depends on edge lengths only)."""
    from trimesh.transformations import rotation_matrix

    parts = [trimesh.creation.box(extents=[0.4, 0.3, 1.4])]
    for x, z, angle in [(-0.08, 0.35, swing), (0.08, -0.35, -swing)]:
        leg = trimesh.creation.cylinder(radius=0.05, height=1.0, sections=12)
        leg.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0]))
        leg.apply_translation([0.0, -0.65, 0.0])  # top on the body's underside (y = -0.15)
        leg.apply_transform(rotation_matrix(angle, [1, 0, 0], point=[0.0, -0.15, 0.0]))
        leg.apply_translation([x, 0.0, z])
        parts.append(leg)
    vertices, faces, offset = [], [], 0
    for part in parts:
        v, f = trimesh.remesh.subdivide_to_size(part.vertices, part.faces, max_edge=max_edge)
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)


def legged_body_feet(rest: trimesh.Trimesh) -> list[np.ndarray]:
    """Vertex indices of leg A's and leg B's foot (the lowest 0.2 of each leg) on the unswung body."""
    v = rest.vertices
    low = v[:, 1] < v[:, 1].min() + 0.2
    return [np.flatnonzero(low & (v[:, 0] < 0)), np.flatnonzero(low & (v[:, 0] > 0))]


def elbow(v: np.ndarray, angle: float = 1.05, blend: float = 0.15) -> np.ndarray:
    """Rotate the half x > 0 about the y axis through the origin by `angle` radians, blended by a smoothstep
    over |x| < blend: a rigid upper and lower arm and a short joint, the way an animation rig bends."""
    t = np.clip((v[:, 0] + blend) / (2 * blend), 0.0, 1.0)
    a = angle * t * t * (3 - 2 * t)
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[:, 0] - s * v[:, 2], v[:, 1], s * v[:, 0] + c * v[:, 2]], axis=1)


def _tube(centres: np.ndarray, radii: np.ndarray, sections: int) -> trimesh.Trimesh:
    """A closed tube around the polyline `centres` (R, 3), ring i of radius radii (R,) (or (R, 2): an ellipse's two
    semi-axes), `sections` vertices per ring, each end closed by a fan around one vertex. Frames by parallel transport
    along the polyline (smooth paths only)."""
    tangent = np.gradient(centres, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.cross(tangent[0], [0.0, 0.0, 1.0] if abs(tangent[0, 2]) < 0.9 else [1.0, 0.0, 0.0])
    frames = []
    for t in tangent:
        normal = normal - (normal @ t) * t
        normal /= np.linalg.norm(normal)
        frames.append((normal, np.cross(t, normal)))
    u = np.array([f[0] for f in frames])
    w = np.array([f[1] for f in frames])
    radii = np.asarray(radii, dtype=np.float64).reshape(len(centres), -1)
    angle = 2 * np.pi * np.arange(sections) / sections
    ring = (centres[:, None, :] + radii[:, :1, None] * np.cos(angle)[None, :, None] * u[:, None, :]
            + radii[:, -1:, None] * np.sin(angle)[None, :, None] * w[:, None, :])
    rings, k = len(centres), sections
    vertices = np.concatenate([ring.reshape(-1, 3), centres[[0, -1]]])
    i = np.arange(rings - 1)[:, None] * k
    j = np.arange(k)[None, :]
    a, b, c, d = i + j, i + (j + 1) % k, i + k + (j + 1) % k, i + k + j
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    first, last = rings * k, rings * k + 1
    faces.append(np.stack([np.full(k, first), (np.arange(k) + 1) % k, np.arange(k)], 1))
    end = (rings - 1) * k
    faces.append(np.stack([np.full(k, last), end + np.arange(k), end + (np.arange(k) + 1) % k], 1))
    mesh = trimesh.Trimesh(vertices, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def striding_body(swing: float = 0.0, step: float = 0.03) -> trimesh.Trimesh:
    """One closed tube: leg A (x = -0.15, z = +0.35, 1.0 long, hanging down -y) up into a thick, lumpy body that
    runs to leg B (x = +0.15, z = -0.35), down leg B; both legs lumpy too, so no part is symmetric. Leg A swings
    about its hip by +swing and leg B by -swing radians about x (blended by a smoothstep over 0.15 of the path on
    either side of each hip, as a rig bends); at 0.7 each foot ends beside where the other was, the case where
    closest points put each leg on the other. The same vertices for every swing (the truth is the identity)."""
    hip_a, hip_b = np.array([-0.15, 0.0, 0.35]), np.array([0.15, 0.0, -0.35])
    leg = np.linspace(0.0, 1.0, 201)[:, None] * np.array([0.0, 1.0, 0.0])
    body = hip_a + np.linspace(0.0, 1.0, 161)[:, None] * (hip_b - hip_a) + np.array([0.0, 0.12, 0.0]) * np.sin(
        np.linspace(0.0, np.pi, 161))[:, None]
    path = np.concatenate([hip_a - leg[::-1], body[1:-1], hip_b - leg])
    kernel = np.exp(-0.5 * (np.arange(-40, 41) / 12.0) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(path[:1], 40, 0), path, np.repeat(path[-1:], 40, 0)])
    smooth = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(3)], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], int(round(arc[-1] / step)) + 1)
    centres = np.stack([np.interp(s, arc, smooth[:, d]) for d in range(3)], axis=1)
    hip_arc = [arc[200], arc[len(path) - 201]]
    body_part = np.clip(np.minimum(s - hip_arc[0], hip_arc[1] - s) / 0.15, 0.0, 1.0)
    lumps = 1 + 0.18 * np.sin(9.0 * s + 0.7) * np.cos(4.3 * s)
    radii = np.stack([(0.07 + 0.11 * body_part) * lumps, (0.06 + 0.09 * body_part) * (2 - lumps)], axis=1)
    mesh = _tube(centres, radii, 20)
    ring_of = np.concatenate([np.repeat(np.arange(len(centres)), 20), [0, len(centres) - 1]])
    v = mesh.vertices.copy()
    for hip, hip_s, sign, side in [(hip_a, hip_arc[0], 1.0, s < hip_arc[0] + 0.15),
                                   (hip_b, hip_arc[1], -1.0, s > hip_arc[1] - 0.15)]:
        t = np.clip((hip_s + 0.15 - s) / 0.3 if sign > 0 else (s - hip_s + 0.15) / 0.3, 0.0, 1.0)
        angle = sign * swing * (t * t * (3 - 2 * t))[ring_of] * side[ring_of]
        c, sn = np.cos(angle), np.sin(angle)
        rel = v - hip
        v = np.where(side[ring_of][:, None], hip + np.stack(
            [rel[:, 0], c * rel[:, 1] - sn * rel[:, 2], sn * rel[:, 1] + c * rel[:, 2]], axis=1), v)
    return trimesh.Trimesh(v, mesh.faces, process=False)


def sinusoid_field(points: np.ndarray, seed: int, wavelengths, low: float) -> np.ndarray:
    """(N, 3) unnormalized texture of points (N, 3): per wavelength, 4 random-phase plane sinusoids in 3D position,
    each with an RGB mix uniform in [low, 1)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(points), 3))
    for wavelength in wavelengths:
        for _ in range(4):
            k = rng.normal(size=3)
            k *= 2 * np.pi / (wavelength * np.linalg.norm(k))
            out += np.sin(points @ k + rng.uniform(0, 2 * np.pi))[:, None] * rng.uniform(low, 1.0, 3)
    return out
