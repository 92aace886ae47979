"""Generated shapes with an analytic deformation, so the ground truth is exact.

Deformations: bend (a plank curled by 90 degrees), twist (a plank twisted by 90 degrees about its
long axis), smooth RBF warp (a lumpy blob, and the Stanford bunny when ../shared/data has it) and
articulated bend (a bar with a 60-degree elbow and a short blend zone).

Variants of each, all with ground truth = the deformed source vertices:
    same       the deformed source mesh itself (same vertices and triangles)
    resampled  points sampled uniformly on the deformed surface (as many as source vertices), no faces
    noise      resampled, plus Gaussian noise with sigma = 0.5% of the diagonal per coordinate
    outliers   resampled, plus outliers making up 10% of the points, uniform in the bbox grown by 10%
    crop       the deformed mesh with 30% of its vertices cut away by a plane
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from .case import Case, bbox_diagonal, crop_mesh

VARIANTS = ("same", "resampled", "noise", "outliers", "crop")
NOISE_SIGMA = 0.005       # of the diagonal, per coordinate
OUTLIER_SHARE = 0.10      # of the final point count
CROP_FRACTION = 0.30      # of the target vertices
SEED = 20240601


# --- shapes --------------------------------------------------------------------------------------

def _box(extents, spacing: float) -> trimesh.Trimesh:
    """A closed box surface meshed as a regular grid of about `spacing` on each face."""
    ext = np.asarray(extents, dtype=np.float64)
    n = np.maximum(1, np.round(ext / spacing).astype(int))
    verts, faces = [], []
    offset = 0
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        gu = np.linspace(-ext[u] / 2, ext[u] / 2, n[u] + 1)
        gw = np.linspace(-ext[w] / 2, ext[w] / 2, n[w] + 1)
        uu, ww = np.meshgrid(gu, gw, indexing="ij")
        idx = np.arange(uu.size).reshape(uu.shape)
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        quad = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        for sign in (-1.0, 1.0):
            p = np.zeros((uu.size, 3))
            p[:, u], p[:, w], p[:, axis] = uu.ravel(), ww.ravel(), sign * ext[axis] / 2
            tri = p[quad]
            outward = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, axis] * sign > 0
            verts.append(p)
            faces.append(np.where(outward[:, None], quad, quad[:, ::-1]) + offset)
            offset += len(p)
    return trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=True)  # merges the shared edges


def plank(size: str) -> trimesh.Trimesh:
    """A 4 x 1 x 0.4 board: its cross-section has no 90-degree symmetry, so a twist is observable."""
    return _box((4.0, 1.0, 0.4), 0.12 if size == "small" else 0.068)


def bar(size: str) -> trimesh.Trimesh:
    """A 4 x 0.7 x 0.5 bar for the articulated case."""
    return _box((4.0, 0.7, 0.5), 0.11 if size == "small" else 0.064)


def blob(size: str) -> trimesh.Trimesh:
    """An ellipsoid with smooth, asymmetric lumps (no symmetry for a warp to hide behind)."""
    sphere = trimesh.creation.icosphere(subdivisions=3 if size == "small" else 4)
    p = sphere.vertices
    r = 1.0 + 0.12 * np.sin(2.1 * p[:, 0] + 0.5) * np.cos(1.7 * p[:, 1]) + 0.08 * np.sin(3.0 * p[:, 2] + 1.0)
    v = p * r[:, None] * np.array([1.5, 1.0, 0.7])
    return trimesh.Trimesh(v, sphere.faces, process=False)


# --- deformations (vertices in, vertices out) -----------------------------------------------------

def bend(v: np.ndarray, angle_deg: float = 90.0) -> np.ndarray:
    """Curl the x axis into an arc of `angle_deg` in the x-z plane (a sheet rolling up)."""
    length = np.ptp(v[:, 0])
    radius = length / np.radians(angle_deg)
    phi = v[:, 0] / radius
    out = v.copy()
    out[:, 0] = (radius - v[:, 2]) * np.sin(phi)
    out[:, 2] = radius - (radius - v[:, 2]) * np.cos(phi)
    return out


def twist(v: np.ndarray, angle_deg: float = 90.0) -> np.ndarray:
    """Rotate each cross-section about x by an angle growing linearly along x."""
    length = np.ptp(v[:, 0])
    a = np.radians(angle_deg) * (v[:, 0] - v[:, 0].min()) / length - np.radians(angle_deg) / 2
    c, s = np.cos(a), np.sin(a)
    out = v.copy()
    out[:, 1] = c * v[:, 1] - s * v[:, 2]
    out[:, 2] = s * v[:, 1] + c * v[:, 2]
    return out


def rbf_warp(v: np.ndarray, magnitude: float = 0.08, centers: int = 8, seed: int = SEED) -> np.ndarray:
    """Add a smooth displacement: Gaussian RBFs (width 25% of the diagonal) at random vertices.

    Scaled so the largest displacement is `magnitude` times the diagonal.
    """
    rng = np.random.default_rng(seed)
    diag = bbox_diagonal(v)
    c = v[rng.choice(len(v), size=centers, replace=False)]
    w = rng.normal(size=(centers, 3))
    sigma = 0.25 * diag
    k = np.exp(-((v[:, None, :] - c[None, :, :]) ** 2).sum(-1) / (2 * sigma**2))
    d = k @ w
    d *= magnitude * diag / np.linalg.norm(d, axis=1).max()
    return v + d


def articulate(v: np.ndarray, angle_deg: float = 60.0, blend: float = 0.15) -> np.ndarray:
    """Rotate the half x > 0 about the y axis through the origin; a smoothstep over |x| < blend."""
    t = np.clip((v[:, 0] + blend) / (2 * blend), 0.0, 1.0)
    a = np.radians(angle_deg) * t * t * (3 - 2 * t)
    c, s = np.cos(a), np.sin(a)
    out = v.copy()
    out[:, 0] = c * v[:, 0] - s * v[:, 2]
    out[:, 2] = s * v[:, 0] + c * v[:, 2]
    return out


# --- assembling cases -------------------------------------------------------------------------------

def make_variant(name: str, description: str, mesh: trimesh.Trimesh, deformed: np.ndarray,
                 variant: str, seed: int = SEED) -> Case:
    """One Case from a source mesh, its deformed vertices and a variant name."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    src = np.asarray(mesh.vertices, dtype=np.float64)
    diag = bbox_diagonal(deformed)
    rng = np.random.default_rng(seed)
    tgt_faces = None
    notes: list[str] = []
    if variant == "same":
        tgt, tgt_faces = deformed.copy(), faces.copy()
    elif variant in ("resampled", "noise", "outliers"):
        surf = trimesh.Trimesh(deformed, faces, process=False)
        tgt, _ = trimesh.sample.sample_surface(surf, len(src), seed=seed)
        tgt = np.asarray(tgt, dtype=np.float64)
        if variant == "noise":
            tgt = tgt + rng.normal(scale=NOISE_SIGMA * diag, size=tgt.shape)
            notes.append(f"Gaussian noise sigma={NOISE_SIGMA:.1%} of diagonal per coordinate")
        elif variant == "outliers":
            n_out = int(round(OUTLIER_SHARE / (1 - OUTLIER_SHARE) * len(tgt)))
            lo, hi = tgt.min(axis=0), tgt.max(axis=0)
            pad = 0.05 * (hi - lo)
            out = rng.uniform(lo - pad, hi + pad, size=(n_out, 3))
            tgt = np.vstack([tgt, out])[rng.permutation(len(tgt) + n_out)]
            notes.append(f"{n_out} uniform outliers ({OUTLIER_SHARE:.0%} of the points)")
    elif variant == "crop":
        tgt, tgt_faces = crop_mesh(deformed, faces, CROP_FRACTION)
        notes.append(f"{CROP_FRACTION:.0%} of the target vertices cut away by a plane")
    else:
        raise ValueError(f"unknown variant {variant!r}")
    return Case(
        name=f"{name}/{variant}", group="synthetic", description=description,
        source_vertices=src, source_faces=faces, target_vertices=tgt, target_faces=tgt_faces,
        gt_vertices=deformed, gt_faces=faces, diagonal=diag, notes=tuple(notes),
    )


def _bunny(data_dir: Path | None) -> trimesh.Trimesh | None:
    if data_dir is None:
        return None
    path = Path(data_dir) / "stanford-scans" / "odedstein" / "bunny.obj"
    if not path.is_file():
        return None
    return trimesh.load(path, process=False, maintain_order=True, force="mesh")


def builders(size: str, data_dir: Path | None) -> dict[str, Callable[[], Case]]:
    """Name -> zero-argument builder, so filtered-out cases are never generated.

    size: "small" (about 700-1000 source vertices, for --quick) or "full" (about 2500-3300).
    """
    base: dict[str, tuple[str, Callable[[], tuple[trimesh.Trimesh, np.ndarray]]]] = {
        "bend": ("plank bent by 90 degrees", lambda: _pair(plank(size), bend)),
        "twist": ("plank twisted by 90 degrees", lambda: _pair(plank(size), twist)),
        "rbf": ("lumpy blob, smooth RBF warp (max 8% of diagonal)", lambda: _pair(blob(size), rbf_warp)),
        "articulated": ("bar with a 60-degree elbow", lambda: _pair(bar(size), articulate)),
    }
    if (data_dir is not None and (Path(data_dir) / "stanford-scans" / "odedstein" / "bunny.obj").is_file()):
        base["bunny"] = ("Stanford bunny (3301 V), smooth RBF warp (max 8% of diagonal)",
                         lambda: _pair(_bunny(data_dir), rbf_warp))
    out: dict[str, Callable[[], Case]] = {}
    for shape, (desc, make) in base.items():
        for variant in VARIANTS:
            out[f"synthetic/{shape}/{variant}"] = (
                lambda shape=shape, desc=desc, make=make, variant=variant:
                make_variant(f"synthetic/{shape}", desc, *make(), variant))
    return out


def _pair(mesh: trimesh.Trimesh, deform) -> tuple[trimesh.Trimesh, np.ndarray]:
    return mesh, deform(np.asarray(mesh.vertices, dtype=np.float64))
