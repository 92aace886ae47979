"""Real shape pairs from ../shared/data, read at run time (research data: never copied into the repo).

Every pair here has a per-vertex ground truth: the two meshes share one vertex order, so the true
position of source vertex i is target vertex i (for a cropped or partial target: vertex i of the full
target, which the target no longer contains).

"Large pose with landmarks" cases (FAUST, horse poses, TOSCA) get 12 landmarks chosen by
farthest-point sampling on the ground truth, the same for every method. jumping-noisy cases use the
landmark files that ship with them (`source_idx target_idx` per line).

Variants (variant_builders, not in the default run: select them with --cases 'variants/*'): the gallop pairs
with the target as a noisy point cloud with uniform outliers (`points+outliers-PP`: points sampled on the target
surface, as many as its vertices, Gaussian noise of POINT_NOISE of the diagonal per coordinate, then PP % of the
final points uniform in the noisy cloud's bounding box).

Left out, each for a stated reason (see SKIPPED): catlion (no dense ground truth; 20 landmarks only),
the raw Stanford range scans (no ground truth), horse-collapse (its own vertex order; kept short).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from .case import Case, bbox_diagonal, crop_mesh, farthest_point_indices

LANDMARK_COUNT = 12
CROP_FRACTION = 0.30
POINT_NOISE = 0.003
"""Noise of the point-cloud variants: Gaussian, sigma this fraction of the diagonal per coordinate."""
OUTLIER_SHARES = (0.0, 0.05, 0.10, 0.20)
"""Uniform outliers of the point-cloud variants, as shares of the final point count."""
VARIANT_SEED = 20240601

SKIPPED = {
    "catlion-landmarks": "no dense ground truth (20 landmark pairs only; lion2cat's provenance is unknown)",
    "stanford-scans/raw-range": "no ground truth (surface distance only); the bunny is used in synthetic/bunny",
}


def _load(path: Path) -> trimesh.Trimesh:
    return trimesh.load(path, process=False, maintain_order=True, force="mesh")


def _load_points(path: Path) -> np.ndarray:
    loaded = trimesh.load(path, process=False, maintain_order=True)
    if isinstance(loaded, trimesh.Scene):
        loaded = trimesh.util.concatenate(list(loaded.dump()))
    return np.asarray(loaded.vertices, dtype=np.float64)


def _pair(name: str, description: str, src_path: Path, tgt_path: Path, *, faces_from: Path | None = None,
          landmarks: str | None = None, landmark_file: Path | None = None, crop: float = 0.0,
          notes: tuple[str, ...] = ()) -> Case:
    src, tgt = _load(src_path), _load(tgt_path)
    faces = np.asarray((_load(faces_from) if faces_from else src).faces, dtype=np.int64)
    sv = np.asarray(src.vertices, dtype=np.float64)
    gt = np.asarray(tgt.vertices, dtype=np.float64)
    if len(sv) != len(gt):
        raise ValueError(f"{name}: vertex counts differ ({len(sv)} vs {len(gt)}); no identity ground truth")
    tv, tf = gt.copy(), faces.copy()
    notes = list(notes)
    if crop:
        tv, tf = crop_mesh(gt, faces, crop)
        notes.append(f"target cropped: {crop:.0%} of its vertices cut away by a plane")
    lm = None
    if landmarks == "fps":
        idx = farthest_point_indices(gt, LANDMARK_COUNT)
        lm = (idx, gt[idx].copy())
        notes.append(f"{LANDMARK_COUNT} landmarks by farthest-point sampling on the ground truth")
    elif landmark_file is not None:
        table = np.loadtxt(landmark_file, ndmin=2).astype(np.int64)
        lm = (table[:, 0].copy(), tv[table[:, 1]].copy())
        exact = float(np.mean(table[:, 0] == table[:, 1]))
        notes.append(f"{len(table)} landmarks from {landmark_file.name} ({exact:.0%} exact)")
    return Case(name=name, group="real", description=description, source_vertices=sv, source_faces=faces,
                target_vertices=tv, target_faces=tf, gt_vertices=gt, gt_faces=faces,
                diagonal=bbox_diagonal(gt), landmarks=lm, notes=tuple(notes))


def _partial(root: Path, as_points: bool) -> Case:
    d = root / "vlasic-partial-test"
    src, whole = _load(d / "source.obj"), _load(d / "whole_target.obj")
    faces = np.asarray(src.faces, dtype=np.int64)
    gt = np.asarray(whole.vertices, dtype=np.float64)
    if as_points:
        tv, tf = _load_points(d / "target_pc.obj"), None
    else:
        part = _load(d / "target_mesh.obj")
        tv, tf = np.asarray(part.vertices, dtype=np.float64), np.asarray(part.faces, dtype=np.int64)
    kind = "points" if as_points else "mesh"
    return Case(
        name=f"real/partial/{kind}", group="real",
        description=f"Fast_RNRR partial test: source to a partial target ({kind}, 9546 of 10002 vertices)",
        source_vertices=np.asarray(src.vertices, dtype=np.float64), source_faces=faces,
        target_vertices=tv, target_faces=tf, gt_vertices=gt, gt_faces=faces, diagonal=bbox_diagonal(gt),
        notes=("ground truth and diagonal from whole_target.obj; 456 source vertices have no counterpart",))


def builders(root: Path, full: bool) -> dict[str, Callable[[], Case]]:
    """Name -> zero-argument builder for every real case whose files exist under `root`."""
    r = Path(root)
    fa, to, ho = r / "faust-registrations", r / "tosca-hires", r / "sumner-horse"
    cr, co, ju = r / "vlasic-crane", r / "elastic-cow-pcow", r / "vlasic-jumping-noisy"
    specs: dict[str, tuple[tuple[Path, ...], Callable[[], Case]]] = {}

    def add(name, files, make):
        specs[name] = (tuple(files), make)

    add("real/cow/001-003", [co / "pcow-001.obj", co / "pcow-003.obj"],
        lambda: _pair("real/cow/001-003", "elastic cow, frames 1 to 3 (non-isometric stretch)",
                      co / "pcow-001.obj", co / "pcow-003.obj"))
    add("real/cow/002-008", [co / "pcow-002.obj", co / "pcow-008.obj"],
        lambda: _pair("real/cow/002-008", "elastic cow, frames 2 to 8 (non-isometric stretch, the largest gap)",
                      co / "pcow-002.obj", co / "pcow-008.obj"))
    add("real/cow/005-008", [co / "pcow-005.obj", co / "pcow-008.obj"],
        lambda: _pair("real/cow/005-008", "elastic cow, frames 5 to 8 (non-isometric stretch)",
                      co / "pcow-005.obj", co / "pcow-008.obj"))
    g = lambda i: ho / "gallop" / f"horse-gallop-{i:04d}.obj"  # noqa: E731
    add("real/gallop/0001-0004", [g(1), g(4)],
        lambda: _pair("real/gallop/0001-0004", "horse gallop, frames 1 to 4", g(1), g(4)))
    add("real/gallop/0006-0009", [g(6), g(9)],
        lambda: _pair("real/gallop/0006-0009", "horse gallop, frames 6 to 9", g(6), g(9)))
    c = lambda i: cr / f"mesh_{i:04d}.obj"  # noqa: E731
    add("real/crane/0000-0005", [c(0), c(5)],
        lambda: _pair("real/crane/0000-0005", "crane, frames 0 to 5", c(0), c(5)))
    add("real/crane/0000-0010-crop", [c(0), c(10)],
        lambda: _pair("real/crane/0000-0010-crop", "crane, frames 0 to 10, target cropped by 30%",
                      c(0), c(10), crop=CROP_FRACTION))
    add("real/faust/000-007-lm", [fa / "tr_reg_000.off", fa / "tr_reg_007.off"],
        lambda: _pair("real/faust/000-007-lm", "FAUST subject 0, pose 0 to pose 7, with landmarks",
                      fa / "tr_reg_000.off", fa / "tr_reg_007.off", landmarks="fps"))
    add("real/horse/ref-05-lm", [ho / "poses" / "horse-reference.obj", ho / "poses" / "horse-05.obj"],
        lambda: _pair("real/horse/ref-05-lm", "Sumner horse, reference to pose 5, with landmarks",
                      ho / "poses" / "horse-reference.obj", ho / "poses" / "horse-05.obj", landmarks="fps"))
    for tag, tf, lf, desc in [
        ("d07", "jump_d07_target.obj", "jump_d07_landmark.txt", "frame 0 to 11, dense noise 0.7"),
        ("s005", "jump_s005_target.obj", "jump_s005_landmark.txt", "frame 0 to 18, 5% sparse noise"),
        ("d03", "jump_d03_target.obj", "jump_d03_landmark.txt", "frame 0 to 11, dense noise 0.3"),
        ("s05", "jump_s05_target.obj", "jump_s05_landmark.txt", "frame 0 to 18, 50% sparse noise"),
    ]:
        nm = f"real/jumping/{tag}-lm"
        add(nm, [ju / "jump_mesh0000_source.obj", ju / tf, ju / lf],
            lambda nm=nm, tf=tf, lf=lf, desc=desc: _pair(
                nm, f"Vlasic jumping, {desc}, with its landmark file", ju / "jump_mesh0000_source.obj", ju / tf,
                landmark_file=ju / lf,
                notes=("ground truth = the noisy target vertices (the clean frame is not in the data): "
                       "the noise sets an error floor",)))
    pt = r / "vlasic-partial-test"
    add("real/partial/mesh", [pt / "source.obj", pt / "whole_target.obj", pt / "target_mesh.obj"],
        lambda: _partial(r, as_points=False))
    add("real/partial/points", [pt / "source.obj", pt / "whole_target.obj", pt / "target_pc.obj"],
        lambda: _partial(r, as_points=True))
    add("real/faust/007-017", [fa / "tr_reg_007.off", fa / "tr_reg_017.off"],
        lambda: _pair("real/faust/007-017", "FAUST pose 7, subject 0 to subject 1 (different person)",
                      fa / "tr_reg_007.off", fa / "tr_reg_017.off"))
    add("real/tosca/wolf0-wolf2-lm", [to / "wolf0.off", to / "wolf2.off"],
        lambda: _pair("real/tosca/wolf0-wolf2-lm", "TOSCA wolf, pose 0 to pose 2, with landmarks",
                      to / "wolf0.off", to / "wolf2.off", landmarks="fps",
                      notes=("TOSCA units (diagonal about 200): trimesh's absolute distance_threshold=0.1 "
                             "default is tiny here",)))
    add("real/tosca/centaur0-centaur3-lm", [to / "centaur0.off", to / "centaur3.off"],
        lambda: _pair("real/tosca/centaur0-centaur3-lm", "TOSCA centaur (15768 V), pose 0 to 3, with landmarks",
                      to / "centaur0.off", to / "centaur3.off", faces_from=to / "centaur0.off", landmarks="fps",
                      notes=("faces of centaur0 used for both (centaur3 has 376 flipped faces)",
                             "TOSCA units (diagonal about 290)")))
    return {name: make for name, (files, make) in specs.items() if all(f.is_file() for f in files)}


def points_with_outliers(case: Case, share: float, seed: int = VARIANT_SEED) -> Case:
    """`case` with its target replaced by a noisy point cloud with uniform outliers: points sampled uniformly on
    the (full) target surface, as many as its vertices, Gaussian noise of POINT_NOISE x the diagonal per
    coordinate, then outliers making `share` of the final count, uniform in the noisy cloud's bounding box. The
    ground truth and the diagonal stay the clean target's."""
    rng = np.random.default_rng(seed)
    surface = trimesh.Trimesh(case.gt_vertices, case.gt_faces, process=False)
    points, _ = trimesh.sample.sample_surface(surface, len(case.gt_vertices), seed=seed)
    points = np.asarray(points, dtype=np.float64) + rng.normal(scale=POINT_NOISE * case.diagonal,
                                                                size=(len(points), 3))
    n_out = int(round(share / (1.0 - share) * len(points)))
    outliers = rng.uniform(points.min(axis=0), points.max(axis=0), size=(n_out, 3))
    points = np.vstack([points, outliers])[rng.permutation(len(points) + n_out)]
    notes = (*case.notes, f"target: {len(case.gt_vertices)} points sampled on the surface, noise sigma "
             f"{POINT_NOISE:.1%} of the diagonal per coordinate, {n_out} uniform outliers in its bounding box "
             f"({share:.0%} of the points)")
    name = case.name.replace("real/", "variants/", 1) + f"/points+outliers-{round(100 * share):02d}"
    return Case(name=name, group="variants", description=case.description + ", target as noisy points with outliers",
                source_vertices=case.source_vertices, source_faces=case.source_faces, target_vertices=points,
                target_faces=None, gt_vertices=case.gt_vertices, gt_faces=case.gt_faces, diagonal=case.diagonal,
                landmarks=case.landmarks, notes=notes)


VARIANT_BASES = ("real/gallop/0001-0004", "real/gallop/0006-0009")
"""The real pairs variant_builders makes point-cloud variants of."""


def variant_builders(root: Path) -> dict[str, Callable[[], Case]]:
    """Name -> builder of the point-cloud variants (points_with_outliers at every OUTLIER_SHARES) of the
    VARIANT_BASES pairs whose files exist under `root`; not part of the default run."""
    base = builders(root, full=True)
    out: dict[str, Callable[[], Case]] = {}
    for name in VARIANT_BASES:
        if name not in base:
            continue
        for share in OUTLIER_SHARES:
            variant = name.replace("real/", "variants/", 1) + f"/points+outliers-{round(100 * share):02d}"
            out[variant] = lambda make=base[name], share=share: points_with_outliers(make(), share)
    return out


def missing(root: Path) -> list[str]:
    """Human-readable lines for the real-data folders that are absent."""
    r = Path(root)
    if not r.is_dir():
        return [f"real-data cases skipped: data folder {r} not found (pass --data DIR)"]
    need = ["faust-registrations", "tosca-hires", "sumner-horse", "vlasic-crane", "elastic-cow-pcow",
            "vlasic-jumping-noisy", "vlasic-partial-test"]
    return [f"real-data folder {r / n} not found: its cases are skipped" for n in need if not (r / n).is_dir()]
