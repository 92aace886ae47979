"""The FAUST same-person pose protocol: register tr_reg_0i0 -> tr_reg_0ij (subject i = 0..9, pose j = 1..9, 90
pairs), with the defaults and no landmarks, beside Fast_RNRR's published per-pair results.

The error is the one Fast_RNRR reports: the RMSE of the registered vertices against their true positions (target
vertex i: all FAUST registrations share one vertex order), divided by the diagonal of the joint bounding box of
source and target. Fast_RNRR's numbers (`fast_rnrr_published_results.json` beside the data, from
Juyong/Fast_RNRR data/Faust/results/Ours/0ij.txt) were measured on its own hardware with SHOT plus
diffusion-pruning initial correspondences.

Targets:
    mesh     the target mesh as it is
    rotated  the target turned by a random rotation (any angle; one per pair, seeded) and sampled as a
             POINT_COUNT-point cloud (area-weighted, seeded); its truth is the rotated target vertex i

    python -m bench.faust [--targets mesh rotated] [--pairs 000-008 ...] [--workers 2] [--json FILE]
                          [--threads 1] [--params JSON] [--markdown FILE]

Each registration runs in a worker process of its own pool (--workers at a time, OPENBLAS_NUM_THREADS=1 and a
thread budget of --threads each, default 1); the time is the register call's wall time in its worker. The threads
change no result: what they split (KD-tree queries, geodesic sources, plane fits) is computed row by row.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from .realdata import _load

DEFAULT_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
FOLDER = "faust-registrations"
PUBLISHED = "fast_rnrr_published_results.json"
POINT_COUNT = 30000
SEED = 20261224
FAIL = 0.03
"""A pair over this normalized RMSE is a failure (the issue's bound; Fast_RNRR has 11 of 90)."""


def pair_names() -> list[str]:
    """The 90 protocol pairs, "0i0-0ij"."""
    return [f"0{i}0-0{i}{j}" for i in range(10) for j in range(1, 10)]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3, 3): the Q of a Gaussian matrix's QR, signs fixed, det +1."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def make_inputs(data: Path, name: str, target: str):
    """Source mesh, target surface (mesh or point cloud) and the true positions (N, 3) of the source's vertices."""
    import trimesh
    src_id, tgt_id = name.split("-")
    src = _load(data / FOLDER / f"tr_reg_{src_id}.off")
    tgt = _load(data / FOLDER / f"tr_reg_{tgt_id}.off")
    truth = np.asarray(tgt.vertices, dtype=np.float64)
    if target == "mesh":
        return src, tgt, truth
    rng = np.random.default_rng([SEED, int(src_id), int(tgt_id)])
    rot = random_rotation(rng)
    centre = truth.mean(axis=0)
    turned = trimesh.Trimesh((truth - centre) @ rot.T + centre, np.asarray(tgt.faces), process=False)
    points, _ = trimesh.sample.sample_surface(turned, POINT_COUNT, seed=int(rng.integers(2**31)))
    return src, trimesh.PointCloud(points), np.asarray(turned.vertices)


def normalized_rmse(vertices: np.ndarray, truth: np.ndarray, source: np.ndarray, target: np.ndarray) -> float:
    """RMSE of vertices (N, 3) against truth (N, 3), over the diagonal of the joint bounding box of the source
    (N, 3) and target (M, 3) points."""
    both = np.vstack([source, target])
    diagonal = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0)))
    return float(np.sqrt(np.mean(np.sum((vertices - truth) ** 2, axis=1))) / diagonal)


def run_pair(data: Path, name: str, target: str, params: dict, threads: int = 1) -> dict:
    """One registration in this process, within a thread budget of `threads`: its normalized RMSE, mean error in %
    of the target's diagonal, time."""
    import solver
    from solver.threads import thread_budget
    src, tgt, truth = make_inputs(data, name, target)
    start = time.perf_counter()
    with thread_budget(threads):
        result = solver.register(src, tgt, params)
    seconds = time.perf_counter() - start
    tgt_points = np.asarray(tgt.vertices)
    diagonal = float(np.linalg.norm(np.ptp(tgt_points, axis=0)))
    mean = float(np.linalg.norm(result.vertices - truth, axis=1).mean() / diagonal * 100)
    return {"pair": name, "target": target, "rmse_n": normalized_rmse(result.vertices, truth,
                                                                     np.asarray(src.vertices), tgt_points),
            "mean_pct": mean, "seconds": seconds, "global_kept": result.global_matching.get("kept"),
            "guided_solve": bool(result.global_matching.get("guided_solve")),
            "disagreement_bound": result.global_matching.get("disagreement_bound"),
            "stretch_kept": result.stretch.get("kept"), "threads": threads,
            "rigid": result.rigid_transform[:3, :3].tolist()}


def _init_worker() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def summarize(rows: list[dict], published: dict) -> dict:
    """Median normalized RMSE, pairs over FAIL, pairs better than Fast_RNRR, median time."""
    errors = np.array([r["rmse_n"] for r in rows])
    theirs = [published.get(r["pair"], {}).get("rmse_n") for r in rows]
    better = sum(1 for r, t in zip(rows, theirs) if t is not None and r["rmse_n"] < t)
    return {"pairs": len(rows), "median": float(np.median(errors)), "over_fail": int(np.sum(errors > FAIL)),
            "better_than_fast_rnrr": better, "median_seconds": float(np.median([r["seconds"] for r in rows]))}


def markdown(rows: list[dict], published: dict) -> str:
    """One line per pair: ours per target (normalized RMSE, seconds) beside Fast_RNRR's."""
    targets = [t for t in ("mesh", "rotated") if any(r["target"] == t for r in rows)]
    by_pair: dict[str, dict] = {}
    for r in rows:
        by_pair.setdefault(r["pair"], {})[r["target"]] = r
    head = " | ".join(f"ours, {t} | s" for t in targets)
    lines = [f"| pair | {head} | Fast_RNRR | s |", "|---" * (2 * len(targets) + 3) + "|"]
    for pair in sorted(by_pair):
        cells = []
        for t in targets:
            r = by_pair[pair].get(t)
            cells += [f"{r['rmse_n']:.4f}", f"{r['seconds']:.1f}"] if r else ["", ""]
        theirs = published.get(pair, {})
        cells += [f"{theirs['rmse_n']:.4f}", f"{theirs['seconds']:.2f}"] if theirs else ["", ""]
        lines.append(f"| {pair} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.faust", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--targets", nargs="*", default=["mesh", "rotated"], choices=["mesh", "rotated"])
    p.add_argument("--pairs", nargs="*", default=None, help="pair names like 000-008 (default: all 90)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1,
                   help="each registration's thread budget (solver.threads; default 1: one core per worker)")
    p.add_argument("--params", default=None, help="JSON object of RegistrationParams fields for every run")
    p.add_argument("--json", type=Path, default=None, help="write every run's row here (JSON lines)")
    p.add_argument("--markdown", type=Path, default=None, help="write the per-pair table here")
    args = p.parse_args(argv)
    if args.threads < 1:
        p.error("--threads must be at least 1")
    if not (args.data / FOLDER).is_dir():
        raise SystemExit(f"no {FOLDER} under {args.data}: pass --data")
    published_path = args.data / FOLDER / PUBLISHED
    published = json.loads(published_path.read_text())["pairs"] if published_path.exists() else {}
    pairs = args.pairs or pair_names()
    params = json.loads(args.params) if args.params else {}
    jobs = [(name, target) for target in args.targets for name in pairs]
    rows: list[dict] = []
    with ProcessPoolExecutor(args.workers, initializer=_init_worker) as pool:
        futures = [pool.submit(run_pair, args.data, name, target, params, args.threads) for name, target in jobs]
        for future in futures:
            row = future.result()
            rows.append(row)
            theirs = published.get(row["pair"], {}).get("rmse_n", float("nan"))
            print(f"{row['pair']} {row['target']:8s} rmse_n {row['rmse_n']:.5f} (Fast_RNRR {theirs:.5f}) "
                  f"mean {row['mean_pct']:.3f} %  {row['seconds']:.1f} s  global {row['global_kept']}", flush=True)
            if args.json:
                with args.json.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
    for target in args.targets:
        chosen = [r for r in rows if r["target"] == target]
        print(target, json.dumps(summarize(chosen, published)))
    if published:
        print("Fast_RNRR", json.dumps(summarize([{"pair": k, **v} for k, v in published.items()
                                                 if k in pairs], published)))
    if args.markdown:
        args.markdown.write_text(markdown(rows, published))


if __name__ == "__main__":
    main()
