"""Textured variants of real pairs, for the photometric term (RegistrationParams.color_*), and their benchmark.

No dataset in ../shared/data has a real texture (only vlasic-partial-test's targets carry vertex colors, one
constant color, and its source none), so the source's rest shape is painted with a procedural texture: sums of
random-phase sinusoids in 3D position at several wavelengths (TEXTURE_SCALES, fractions of the diagonal), each
with its own RGB mix. The texture moves with the surface: the target gets the colors through the ground-truth
correspondence (vertex i's color on a mesh target with the same vertices; barycentric colors on a point cloud
sampled from the ground-truth mesh).

Variants:
    tex     the colors as they are (mesh target)
    gain    the target's colors times GAIN plus OFFSET (another camera or lighting)
    noise   Gaussian noise of COLOR_NOISE on every target color channel
    points  a point-cloud target (as many points as the source has vertices, sampled on the ground truth)

    python -m bench.color [--cases NAME ...] [--variants tex gain ...] [--weights 1.0 ...] [--seeds 7 11 ...]

runs each case with the colors at each weight and once without (color_weight 0) in this process, one run at a
time, and prints mean %, % of vertices under 1 % and CPU seconds (process_time of the register call).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from . import metrics, realdata, synthetic
from .case import Case

TEXTURE_SCALES = (0.04, 0.08, 0.16)
"""Wavelengths of the texture's sinusoids, as fractions of the diagonal."""
WAVES_PER_SCALE = 4
GAIN, OFFSET = 0.8, 0.12
COLOR_NOISE = 0.05
SEED = 7
VARIANTS = ("tex", "gain", "noise", "points")
DEFAULT_CASES = ("real/gallop/0001-0004", "real/gallop/0006-0009", "real/cow/005-008", "real/cow/002-008",
                 "synthetic/bunny/resampled")
DEFAULT_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def procedural_texture(points: np.ndarray, diagonal: float, seed: int = SEED) -> np.ndarray:
    """(N, 3) sRGB colors in [0, 1] of points (N, 3): band-limited random-phase sinusoids in 3D position."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(points), 3))
    for scale in TEXTURE_SCALES:
        for _ in range(WAVES_PER_SCALE):
            k = rng.normal(size=3)
            k *= 2 * np.pi / (scale * diagonal * np.linalg.norm(k))
            out += np.sin(points @ k + rng.uniform(0, 2 * np.pi))[:, None] * rng.uniform(0.2, 1.0, 3)
    lo, hi = np.percentile(out, 1, axis=0), np.percentile(out, 99, axis=0)
    return np.clip((out - lo) / (hi - lo), 0.0, 1.0)


def textured(case: Case, variant: str, seed: int = SEED) -> Case:
    """`case` with source colors painted on its rest shape and the target's carried through the ground truth."""
    colors = procedural_texture(case.source_vertices, case.diagonal, seed)
    rng = np.random.default_rng(seed + 1)
    tgt_vertices, tgt_faces = case.target_vertices, case.target_faces
    notes = list(case.notes)
    if variant == "points":
        mesh = trimesh.Trimesh(case.gt_vertices, case.gt_faces, process=False)
        tgt_vertices, face = trimesh.sample.sample_surface(mesh, len(case.source_vertices), seed=seed)
        tri = mesh.triangles[face]
        bary = trimesh.triangles.points_to_barycentric(tri, tgt_vertices)
        target_colors = np.clip(np.einsum("pk,pkc->pc", bary, colors[case.gt_faces[face]]), 0.0, 1.0)
        tgt_vertices, tgt_faces = np.asarray(tgt_vertices, dtype=np.float64), None
        notes.append("target: points sampled on the ground truth, barycentric colors")
    else:
        if case.target_kind != "mesh" or len(case.target_vertices) != len(case.gt_vertices):
            raise ValueError(f"{case.name}: variant {variant!r} needs the full ground-truth mesh as target")
        target_colors = colors.copy()
        if variant == "gain":
            target_colors = np.clip(GAIN * target_colors + OFFSET, 0.0, 1.0)
            notes.append(f"target colors x {GAIN} + {OFFSET}")
        elif variant == "noise":
            target_colors = np.clip(target_colors + rng.normal(scale=COLOR_NOISE, size=target_colors.shape), 0, 1)
            notes.append(f"Gaussian color noise {COLOR_NOISE} per channel on the target")
        elif variant != "tex":
            raise ValueError(f"unknown variant {variant!r}")
    return replace(case, name=f"{case.name}/{variant}", target_vertices=tgt_vertices, target_faces=tgt_faces,
                   source_colors=colors, target_colors=target_colors, notes=tuple(notes))


def base_case(name: str, data: Path) -> Case:
    """A real pair, or the synthetic warped bunny (its mesh target; the points variant samples its own)."""
    if name.startswith("synthetic/"):
        shape = name.split("/")[1]
        return synthetic.builders("full", data)[f"synthetic/{shape}/same"]()
    return realdata.builders(data, True)[name]()


def run(case: Case, params: dict) -> dict:
    import solver

    src = solver.validate_surface(case.source_vertices, case.source_faces, case.source_colors, name="source")
    tgt = solver.validate_surface(case.target_vertices, case.target_faces, case.target_colors, name="target")
    t0 = time.process_time()
    res = solver.register(src, tgt, params=params, landmarks=case.landmarks)
    cpu = time.process_time() - t0
    scores = metrics.score(res.vertices, case)
    return {"mean": scores["mean"], "under_1": scores["under_1"], "cpu": cpu, "iterations": res.iterations,
            "color": res.metrics()["color"]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.color", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--cases", nargs="*", default=list(DEFAULT_CASES))
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--weights", nargs="*", type=float, default=[None],
                   help="color_weight values to run (default: the automatic weight); 0 (no color) always runs")
    p.add_argument("--params", default=None, help="JSON object of further RegistrationParams fields for every run")
    p.add_argument("--no-baseline", action="store_true", help="skip the color_weight 0 run")
    p.add_argument("--seeds", nargs="*", type=int, default=[SEED],
                   help="texture seeds (procedural_texture); each case runs once per seed")
    p.add_argument("--json", type=Path, default=None, help="append one JSON line per run here")
    args = p.parse_args(argv)
    extra = json.loads(args.params) if args.params else {}
    print("| case | variant | seed | color_weight | mean % | <1% share | cpu s | iters | color pairs |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.cases:
        base = base_case(name, args.data)
        for variant in args.variants:
            for seed in args.seeds:
                case = textured(base, variant, seed)
                weights = ([] if args.no_baseline else [0.0]) + list(args.weights)
                for weight in weights:
                    params = {**extra, "color_weight": weight}
                    out = run(case, params)
                    shown = "auto" if weight is None else f"{weight:g}"
                    print(f"| {name} | {variant} | {seed} | {shown} | {out['mean']:.3f} | {out['under_1']:.1f} "
                          f"| {out['cpu']:.1f} | {out['iterations']} | {out['color'].get('pairs', '-')} |", flush=True)
                    if args.json is not None:
                        with open(args.json, "a") as fh:
                            fh.write(json.dumps({"case": name, "variant": variant, "seed": seed, "params": params,
                                                 **out}) + "\n")


if __name__ == "__main__":
    main()
