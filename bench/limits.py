"""Where the remaining error of a registration lies, and what removes it.

    python -m bench.limits                                  # the moderate-deformation cases
    python -m bench.limits --cases 'real/gallop/*' --landmarks 0,50,200
    python -m bench.limits --params '{"regularizer": "elastic"}'
    python -m bench.limits --sequence gallop --variant clean   # the same split per frame of a sequence

For each case, solver.register (default parameters unless --params) against the ground truth:

- the error split into its component along the true surface normal and the tangential rest
  (% of the target diagonal, means over all vertices and over the vertices whose error is over 1 %);
- the ground truth's stretch around those vertices: the mean |log(l_target / l_source)| over the mesh
  edges at a vertex, for the over-1 % vertices and for the rest (0 for an isometry, 0.1 for about 10 %
  longer or shorter edges);
- the same registration given L exact landmarks (farthest-point sample of the source vertices, each with
  its true target position), for each L of --landmarks: how much correct correspondence information the
  case needs.

A large tangential share on strongly stretched regions says the error is sliding along the surface where
the shape stretches: the data term (distances to the target surface) does not see it, and the regularizer
decides where the stretched skin goes. With --sequence, solver.register_sequence on one of bench.sequences'
animations (the clean first frame as the template) and the same split per frame, the stretch measured from
the template. Data: ../shared/data, read at run time, never copied.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
from pathlib import Path

import numpy as np
import trimesh

import solver

from . import realdata, synthetic
from .case import Case, farthest_point_indices

DEFAULT_CASES = ("real/gallop/0001-0004", "real/gallop/0006-0009", "real/cow/001-003", "real/cow/005-008",
                 "real/crane/0000-0010-crop", "synthetic/bunny/resampled", "synthetic/bunny/noise",
                 "synthetic/bunny/outliers")


def vertex_stretch(source: np.ndarray, truth: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) mean |log(l_truth / l_source)| over the mesh edges at each vertex (0 for a vertex on no edge)."""
    edges = trimesh.Trimesh(source, faces, process=False).edges_unique          # (E, 2)
    l0 = np.linalg.norm(source[edges[:, 0]] - source[edges[:, 1]], axis=1)
    l1 = np.linalg.norm(truth[edges[:, 0]] - truth[edges[:, 1]], axis=1)
    ok = (l0 > 0) & (l1 > 0)
    log_ratio = np.zeros(len(edges))
    log_ratio[ok] = np.abs(np.log(l1[ok] / l0[ok]))
    total = np.bincount(edges.ravel(), weights=np.repeat(log_ratio, 2), minlength=len(source))
    count = np.bincount(edges.ravel(), minlength=len(source))
    return np.divide(total, count, out=np.zeros(len(source)), where=count > 0)


def error_split(vertices: np.ndarray, case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex error, its normal and its tangential component (N,) each, in % of the case diagonal."""
    diff = (vertices - case.gt_vertices) / case.diagonal * 100.0                # (N, 3)
    normals = np.asarray(trimesh.Trimesh(case.gt_vertices, case.gt_faces, process=False).vertex_normals)
    along = np.einsum("ij,ij->i", diff, normals)
    tangential = np.linalg.norm(diff - along[:, None] * normals, axis=1)
    return np.linalg.norm(diff, axis=1), np.abs(along), tangential


def _inputs(case: Case):
    src = trimesh.Trimesh(case.source_vertices, case.source_faces, process=False)
    tgt = (case.target_vertices if case.target_faces is None
           else trimesh.Trimesh(case.target_vertices, case.target_faces, process=False))
    return src, tgt


def study(case: Case, params: dict, landmark_counts: list[int]) -> dict:
    """The split for `case` registered as the benchmark does (with the case's own landmarks, if any), then with
    each count of exact landmarks instead."""
    src, tgt = _inputs(case)
    row = _split_row(case, solver.register(src, tgt, params, landmarks=case.landmarks).vertices)
    for count in landmark_counts:
        if count <= 0:
            continue
        index = farthest_point_indices(case.source_vertices, count)
        with_lm = solver.register(src, tgt, params, landmarks=(index, case.gt_vertices[index]))
        e = np.linalg.norm(with_lm.vertices - case.gt_vertices, axis=1) / case.diagonal * 100.0
        row["landmarks"][count] = {"mean": float(e.mean()), "under_1": float(100 * np.mean(e < 1.0))}
    return row


def sequence_study(root: Path, name: str, variant: str, params: dict) -> list[dict]:
    """Per frame of a bench.sequences animation: mean error, its split, and the stretch from the template."""
    from .sequences import load_sequence, make_frames
    truth, faces = load_sequence(root, name, None)
    result = solver.register_sequence(trimesh.Trimesh(truth[0], faces, process=False),
                                      make_frames(truth, faces, variant), params or None)
    rows = []
    for t, (frame, gt) in enumerate(zip(result.frames, truth)):
        case = Case(name=f"{name}/{variant}/frame {t}", group="sequence", description="", source_vertices=truth[0],
                    source_faces=faces, target_vertices=gt, target_faces=faces, gt_vertices=gt, gt_faces=faces,
                    diagonal=float(np.linalg.norm(gt.max(axis=0) - gt.min(axis=0))))
        rows.append(_split_row(case, frame.vertices))
    return rows


def _split_row(case: Case, vertices: np.ndarray) -> dict:
    err, normal, tangential = error_split(vertices, case)
    stretch = vertex_stretch(case.source_vertices, case.gt_vertices, case.source_faces)
    over = err > 1.0
    return {
        "case": case.name, "mean": float(err.mean()), "under_1": float(100 * np.mean(~over)),
        "normal": float(normal.mean()), "tangential": float(tangential.mean()),
        "over_normal": float(normal[over].mean()) if over.any() else 0.0,
        "over_tangential": float(tangential[over].mean()) if over.any() else 0.0,
        "stretch_over": float(stretch[over].mean()) if over.any() else 0.0,
        "stretch_rest": float(stretch[~over].mean()) if (~over).any() else 0.0, "landmarks": {},
    }


def markdown(rows: list[dict], landmark_counts: list[int]) -> str:
    counts = [c for c in landmark_counts if c > 0]
    head = ("| case | mean % | <1 % share | normal / tangential % | over-1 % vertices: normal / tangential % | "
            "GT stretch: over-1 % / rest |" + "".join(f" {c} exact landmarks: mean %, <1 % |" for c in counts))
    out = [head, "|" + "---|" * (6 + len(counts))]
    for r in rows:
        lm = "".join(f" {r['landmarks'][c]['mean']:.2f}, {r['landmarks'][c]['under_1']:.1f} |" for c in counts)
        out.append(f"| {r['case']} | {r['mean']:.2f} | {r['under_1']:.1f} | {r['normal']:.2f} / {r['tangential']:.2f}"
                   f" | {r['over_normal']:.2f} / {r['over_tangential']:.2f} | {r['stretch_over']:.3f} / "
                   f"{r['stretch_rest']:.3f} |{lm}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    ap.add_argument("--cases", nargs="*", default=list(DEFAULT_CASES), help="case names or fnmatch patterns")
    ap.add_argument("--params", default=None,
                    help="RegistrationParams as JSON; with --sequence, SequenceParams (pair fields go under "
                         "\"registration\")")
    ap.add_argument("--landmarks", default="50,200", help="comma-separated exact landmark counts (0: none)")
    ap.add_argument("--sequence", default=None, help="a bench.sequences animation (crane, gallop, cow) instead")
    ap.add_argument("--variant", default="clean", help="with --sequence: clean, noise or crop")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"no data at {args.data}: nothing to run")
        return 0
    if args.sequence:
        rows = sequence_study(args.data, args.sequence, args.variant, json.loads(args.params) if args.params else {})
        print(markdown(rows, []))
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return 0
    builders = dict(synthetic.builders("full", args.data))
    builders.update(realdata.builders(args.data, full=True))
    chosen = [n for n in builders if any(fnmatch.fnmatch(n, pat) for pat in args.cases)]
    params = json.loads(args.params) if args.params else {}
    counts = [int(c) for c in args.landmarks.split(",") if c.strip()]
    rows = []
    for name in chosen:
        rows.append(study(builders[name](), params, counts))
        print(json.dumps(rows[-1]), flush=True)
    print(markdown(rows, counts))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
