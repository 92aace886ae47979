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
                          [--scales 0.04 0.08 0.16] [--model-check]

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


def procedural_texture(points: np.ndarray, diagonal: float, seed: int = SEED,
                       scales: tuple[float, ...] = TEXTURE_SCALES) -> np.ndarray:
    """(N, 3) sRGB colors in [0, 1] of points (N, 3): band-limited random-phase sinusoids in 3D position, at the
    wavelengths `scales` (fractions of the diagonal)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(points), 3))
    for scale in scales:
        for _ in range(WAVES_PER_SCALE):
            k = rng.normal(size=3)
            k *= 2 * np.pi / (scale * diagonal * np.linalg.norm(k))
            out += np.sin(points @ k + rng.uniform(0, 2 * np.pi))[:, None] * rng.uniform(0.2, 1.0, 3)
    lo, hi = np.percentile(out, 1, axis=0), np.percentile(out, 99, axis=0)
    return np.clip((out - lo) / (hi - lo), 0.0, 1.0)


def textured(case: Case, variant: str, seed: int = SEED, scales: tuple[float, ...] = TEXTURE_SCALES) -> Case:
    """`case` with source colors painted on its rest shape (procedural_texture at `scales`) and the target's carried
    through the ground truth."""
    colors = procedural_texture(case.source_vertices, case.diagonal, seed, scales)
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
    report = res.metrics()
    return {"mean": scores["mean"], "under_1": scores["under_1"], "cpu": cpu, "iterations": res.iterations,
            "color": report["color"], "stretch": report.get("stretch", {}), "timings": res.timings}


def model_check(case: Case) -> dict:
    """How well the photometric term's color model fits at the ground truth: for each source vertex at its true
    position p (solver units), the luminance residual c_s - (c_t + d_t · (p - v_t)) against its nearest target point
    t (the term's model: solver.photometric), and c_s - c_t without the gradient. Returns their RMS, the luminance's
    standard deviation over the source and the median distance from p to v_t (solver units: fractions of the
    source's diagonal). No gain and offset is fitted (color_normalize), so the gain variant measures its 0.8 x +
    0.12 mismatch too: use it on the tex, noise and points variants. Where the texture is finer than the points
    resolve it, the gradient fitted from the neighbours explains nothing and the model's residual at the truth
    stays near the no-gradient one."""
    import solver
    from solver.geometry import as_surface
    from solver.photometric import color_values, target_color_field
    from solver.source import solver_frame
    from solver.target import prepare_target

    src = solver.validate_surface(case.source_vertices, case.source_faces, case.source_colors, name="source")
    tgt = solver.validate_surface(case.target_vertices, case.target_faces, case.target_colors, name="target")
    params = solver.RegistrationParams()
    frame = solver_frame(as_surface(src), params.normal_neighbors)
    target = prepare_target(frame.surface(as_surface(tgt)), params.normal_neighbors, params.max_target_points)
    truth = frame.to(case.gt_vertices)
    field = target_color_field(target, "luminance")
    source = color_values(case.source_colors, "luminance")[:, 0]
    offset, nearest = target.tree.query(truth, k=1)
    nearest = target.usable_index[np.asarray(nearest)]          # the tree holds the usable points only
    plain = source - field.values[nearest, 0]
    model = plain - np.einsum("pi,pi->p", field.gradients[nearest, 0], truth - target.points[nearest])
    return {"model_rms": float(np.sqrt(np.mean(model ** 2))), "plain_rms": float(np.sqrt(np.mean(plain ** 2))),
            "luminance_std": float(np.std(source)), "offset_median": float(np.median(offset))}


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
    p.add_argument("--scales", nargs="+", type=float, default=list(TEXTURE_SCALES),
                   help="the texture's wavelengths, fractions of the diagonal (default %(default)s)")
    p.add_argument("--model-check", action="store_true",
                   help="only the color model's residual at the ground truth, per case, variant and seed (model_check; "
                        "--weights, --params and --json do not apply)")
    args = p.parse_args(argv)
    extra = json.loads(args.params) if args.params else {}
    if args.model_check:
        print("| case | variant | seed | source vertices | luminance std | residual rms: model / no gradient "
              "| median distance to the nearest target point |")
        print("|---|---|---|---|---|---|---|")
        for name in args.cases:
            base = base_case(name, args.data)
            for variant in args.variants:
                for seed in args.seeds:
                    r = model_check(textured(base, variant, seed, tuple(args.scales)))
                    print(f"| {name} | {variant} | {seed} | {len(base.source_vertices)} | {r['luminance_std']:.3f} "
                          f"| {r['model_rms']:.4f} / {r['plain_rms']:.4f} | {r['offset_median']:.4f} |", flush=True)
        return
    print("| case | variant | seed | color_weight | mean % | <1% share | cpu s | iters | color pairs |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.cases:
        base = base_case(name, args.data)
        for variant in args.variants:
            for seed in args.seeds:
                case = textured(base, variant, seed, tuple(args.scales))
                weights = ([] if args.no_baseline else [0.0]) + list(args.weights)
                for weight in weights:
                    params = {**extra, "color_weight": weight}
                    out = run(case, params)
                    shown = "auto" if weight is None else f"{weight:g}"
                    print(f"| {name} | {variant} | {seed} | {shown} | {out['mean']:.3f} | {out['under_1']:.1f} "
                          f"| {out['cpu']:.1f} | {out['iterations']} | {out['color'].get('pairs', '-')} |", flush=True)
                    if args.json is not None:
                        with open(args.json, "a") as fh:
                            fh.write(json.dumps({"case": name, "variant": variant, "seed": seed,
                                                 "scales": args.scales, "params": params, **out}) + "\n")


if __name__ == "__main__":
    main()
