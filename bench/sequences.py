"""Sequences: solver.register_sequence on the real animations in ../shared/data, against ground truth.

    python -m bench.sequences                          # all three sequences, clean / noise / crop
    python -m bench.sequences --sequences crane --variants noise --frames 8
    python -m bench.sequences --variants noise_self --noise 0.0025   # no template, 0.25 % noise
    python -m bench.sequences --scaling                # joint-solve time against the frame count
    python -m bench.sequences --urshape --sequences cow   # first frame cropped: first-frame template vs urshape

Data (read at run time, never copied into the repository): vlasic-crane (16 frames, 10002 vertices),
sumner-horse/gallop (12 frames, 8431), elastic-cow-pcow (10 frames, 2904). Every frame shares the
template's vertex order, so template vertex i's true position in frame t is frame t's vertex i.

Variants: "clean" (the frames as meshes), "noise" (each frame resampled as a point cloud of as many
points as it has vertices, plus Gaussian noise of 0.5% of its diagonal, --noise), "crop" (every third frame,
t = 2, 5, 8, ..., cut by a plane that removes 30% of its vertices); the template is the clean first frame.
"noise_self": the noise variant's frames with no template, so the first noisy frame is the template; its
points are measured against their own truth (each sampled point keeps its barycentric coordinates in its
face), so every frame's error includes the template's own noise (~0.8 % at 0.5 % noise).

Measures, per frame: the mean over template vertices of |registered - true| in % of the frame's
bounding-box diagonal (the full, clean frame's); drift = the least-squares slope of that error over
the frame index (% per frame); frames/s = (T - 1) / (time after the first frame's registration);
"tracked" is the same solve before the global refinement (and before the template's fusion). "template to true
surface": the mean distance of the template used (the fused one when SequenceParams.fuse_template fused it) to frame
0's true surface; "anchored": the per-frame error against each template point's truth taken at its closest point on
frame 0's true surface (barycentric in its face, carried to every frame), the motion's error without the template's
offset along the surface. "pairwise" registers the template into a
few frames independently with solver.register (default: the middle and the last frame).

--texture paints the template (the clean frame 0) with bench.color.procedural_texture and carries the colors to
every frame through the ground truth (vertex i's color on the meshes, cropped ones keeping their vertices'; on the
resampled point clouds each point's barycentric color in its face, before its noise), so the photometric term runs
(solver.sequence.color); `--texture gain` / `--texture noise` also change the frames' colors as bench.color's
variants do; `--params '{"registration": {"color_weight": 0}}'` runs the same frames without the term.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import trimesh

import solver

from .case import CROP_DIRECTION, crop_mesh

NOISE = 0.005
CROP = 0.30
CROP_EVERY = 3

SEQUENCES = {
    "crane": ("vlasic-crane", lambda d: sorted(d.glob("mesh_*.obj"))),
    "gallop": ("sumner-horse/gallop", lambda d: sorted(d.glob("horse-gallop-*.obj"))),
    "cow": ("elastic-cow-pcow", lambda d: sorted(d.glob("pcow-*.obj"))),
}


def _load(path: Path) -> trimesh.Trimesh:
    return trimesh.load(path, process=False, maintain_order=True, force="mesh")


def load_sequence(root: Path, name: str, frames: int | None):
    folder, lister = SEQUENCES[name]
    paths = lister(Path(root) / folder)
    if frames:
        paths = paths[:frames]
    meshes = [_load(p) for p in paths]
    faces = np.asarray(meshes[0].faces, dtype=np.int64)
    return [np.asarray(m.vertices, dtype=np.float64) for m in meshes], faces


def make_frames(truth, faces, variant: str, seed: int = 0, noise: float = NOISE, colors: np.ndarray | None = None):
    """The frames of one variant: 'clean' meshes, 'noise' (point clouds resampled per frame with Gaussian noise of
    `noise` x the diagonal per coordinate), 'noise_self' (the same frames, registered with no template: the first
    noisy frame is the template, see noisy_template_truth), 'crop' (every CROP_EVERY-th frame cropped).

    colors (N, 3): the template vertices' colors, carried to every frame through the ground truth (the frames are
    then solver.Surface objects with colors; see the module's --texture)."""
    out = []
    for t, v in enumerate(truth):
        if variant == "clean":
            out.append(_frame(v, faces, colors))
        elif variant in ("noise", "noise_self"):
            out.append(noisy_frame(v, faces, seed, t, noise, colors))
        elif variant == "crop":
            if t % CROP_EVERY == CROP_EVERY - 1:
                cv, cf, index = _crop_with_index(v, faces, CROP)
                out.append(_frame(cv, cf, None if colors is None else colors[index]))
            else:
                out.append(_frame(v, faces, colors))
        else:
            raise ValueError(variant)
    return out


def _recolored(frame, texture: str, seed: int):
    """A textured frame with bench.color's 'gain' (colors x GAIN + OFFSET) or 'noise' (+ Gaussian COLOR_NOISE per
    channel) applied to its colors (the template keeps its own)."""
    from .color import COLOR_NOISE, GAIN, OFFSET
    colors = frame.colors
    if texture == "gain":
        colors = GAIN * colors + OFFSET
    elif texture == "noise":
        colors = colors + np.random.default_rng(1000 + seed).normal(scale=COLOR_NOISE, size=colors.shape)
    else:
        raise ValueError(f"unknown texture variant {texture!r}")
    return solver.validate_surface(frame.vertices, frame.faces, np.clip(colors, 0.0, 1.0), name="frame")


def _frame(vertices, faces, colors):
    """A mesh frame: a trimesh.Trimesh without colors (as before colors existed), else a solver.Surface."""
    if colors is None:
        return trimesh.Trimesh(vertices, faces, process=False)
    return solver.validate_surface(vertices, faces, colors, name="frame")


def noisy_frame(vertices, faces, seed: int, t: int, noise: float = NOISE, colors: np.ndarray | None = None):
    """Frame t of the 'noise' variant (make_frames): points resampled on the mesh vertices (N, 3) / faces with
    Gaussian noise of `noise` x its diagonal per coordinate (seeds seed + t and seed + 100 + t); a PointCloud, or a
    solver.Surface with the colors (N, 3) carried barycentrically."""
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    pts, face_index = sample_frame(vertices, faces, seed + t)
    rng = np.random.default_rng(seed + 100 + t)
    noisy = pts + rng.normal(scale=noise * diag, size=pts.shape)
    if colors is None:
        return trimesh.PointCloud(noisy)
    bary = trimesh.triangles.points_to_barycentric(vertices[faces[face_index]], pts)
    carried = np.clip(np.einsum("pk,pkc->pc", bary, colors[faces[face_index]]), 0.0, 1.0)
    return solver.validate_surface(noisy, None, carried, name=f"frame {t}")


def sample_frame(vertices, faces, seed: int):
    """As many points sampled on the mesh as it has vertices: points (P, 3) and their faces (P,)."""
    pts, face_index = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, faces, process=False), len(vertices),
                                                    seed=seed)
    return np.asarray(pts), face_index


def noisy_template_truth(truth, faces, seed: int = 0) -> list[np.ndarray]:
    """Ground truth per frame for the points of the first 'noise_self' frame taken as the template (make_frames
    with the same seed): each point sampled on frame 0 (before its noise) keeps its barycentric coordinates in its
    face in every frame."""
    pts, face_index = sample_frame(truth[0], faces, seed)
    corners = faces[face_index]                                                       # (P, 3)
    bary = trimesh.triangles.points_to_barycentric(truth[0][corners], np.asarray(pts))  # (P, 3)
    return [np.einsum("pk,pkd->pd", bary, v[corners]) for v in truth]


def errors(vertices, truth, diag: float | None = None) -> float:
    """Mean |vertices - truth| in % of `diag` (default: truth's bounding-box diagonal)."""
    if diag is None:
        diag = float(np.linalg.norm(truth.max(0) - truth.min(0)))
    return float(100.0 * np.linalg.norm(vertices - truth, axis=1).mean() / diag)


def template_surface_error(mesh0: trimesh.Trimesh, template: np.ndarray, faces):
    """The template's (N, 3) mean distance to frame 0's true surface `mesh0` (the template is in frame 0's pose),
    and each template point's anchor there: the face (N,) of its closest point and that point's barycentric
    coordinates (N, 3), which carried to frame t give the template point's truth in that frame whatever its position
    along the surface (the 'anchored' error: the motion's error, without the template's tangential offset)."""
    closest, dist, tri = trimesh.proximity.closest_point(mesh0, template)
    bary = trimesh.triangles.points_to_barycentric(mesh0.vertices[faces[tri]], closest)
    return float(dist.mean()), tri, bary


def mesh_errors(true_mesh: trimesh.Trimesh, vertices: np.ndarray, faces: np.ndarray, diag: float) -> dict:
    """The template's mesh (SequenceResult.template_mesh_*, in frame 0's pose) against frame 0's true surface, in %
    of `diag`: mesh_distance, the mean distance of the mesh's vertices to the true surface (its accuracy);
    mesh_coverage and mesh_coverage_p99, the mean and 99th percentile of the true vertices' distance to the mesh's
    surface (a hole or a missing part shows there); its vertex and face counts."""
    _, accuracy, _ = trimesh.proximity.closest_point(true_mesh, vertices)
    _, reach, _ = trimesh.proximity.closest_point(trimesh.Trimesh(vertices, faces, process=False), true_mesh.vertices)
    return {"mesh_vertices": int(len(vertices)), "mesh_faces": int(len(faces)),
            "mesh_distance": float(100.0 * accuracy.mean() / diag),
            "mesh_coverage": float(100.0 * reach.mean() / diag),
            "mesh_coverage_p99": float(100.0 * np.percentile(reach, 99) / diag)}


SEAM_BAND = 3.0
"""seam_errors looks at the true surface within this many edge lengths of frame 0's crop plane."""


def seam_errors(true0: np.ndarray, faces: np.ndarray, template: np.ndarray, mesh_vertices=None,
                mesh_faces=None) -> dict:
    """Where frame 0's crop ends and the parts other frames added begin (run_urshape's cropped frame 0), in units
    of the true mesh's mean edge length (its spacing): the true vertices (of true0 (N, 3), frame 0's whole true
    mesh) within SEAM_BAND spacings of the crop plane, and their distance to the nearest template point
    (seam_point_gap_max / _p95: a gap in the urshape shows there) and, with a mesh, to its surface
    (seam_mesh_gap_max / _p95), and the mesh's vertices in the band's distance to the true surface
    (seam_mesh_offset_max / _p95: the offset near the seam, where a piece carried from another frame meets frame 0's
    points; it holds that piece's registration error near the seam, a jump between the pieces included)."""
    from scipy.spatial import cKDTree
    d = np.asarray(CROP_DIRECTION) / np.linalg.norm(CROP_DIRECTION)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    spacing = float(np.linalg.norm(true0[edges[:, 0]] - true0[edges[:, 1]], axis=1).mean())
    plane = np.quantile(true0 @ d, 1.0 - CROP)
    band = np.abs(true0 @ d - plane) <= SEAM_BAND * spacing
    gap, _ = cKDTree(template).query(true0[band])
    out = {"seam_spacing": spacing, "seam_vertices": int(band.sum()), "seam_point_gap_max": float(gap.max() / spacing),
           "seam_point_gap_p95": float(np.percentile(gap, 95) / spacing)}
    if mesh_faces is not None:
        true_mesh = trimesh.Trimesh(true0, faces, process=False)
        _, reach, _ = trimesh.proximity.closest_point(trimesh.Trimesh(mesh_vertices, mesh_faces, process=False),
                                                      true0[band])
        near = np.abs(mesh_vertices @ d - plane) <= SEAM_BAND * spacing
        _, offset, _ = trimesh.proximity.closest_point(true_mesh, mesh_vertices[near])
        out.update({"seam_mesh_gap_max": float(reach.max() / spacing),
                    "seam_mesh_gap_p95": float(np.percentile(reach, 95) / spacing),
                    "seam_mesh_offset_max": float(offset.max() / spacing),
                    "seam_mesh_offset_p95": float(np.percentile(offset, 95) / spacing)})
    return out


def drift(errs) -> float:
    t = np.arange(len(errs))
    return float(np.polyfit(t, errs, 1)[0]) if len(errs) > 1 else 0.0


def run_case(root, name, variant, frames, pairwise, params, noise: float = NOISE, texture: str | None = None):
    truth, faces = load_sequence(root, name, frames)
    colors = None
    if texture:
        from .color import procedural_texture
        colors = procedural_texture(truth[0], float(np.linalg.norm(np.ptp(truth[0], axis=0))))
    data = make_frames(truth, faces, variant, noise=noise, colors=colors)
    if texture and texture != "tex":
        data = [_recolored(frame, texture, seed=t) for t, frame in enumerate(data)]
    template = _frame(truth[0], faces, colors)
    diags = [float(np.linalg.norm(np.ptp(v, axis=0))) for v in truth]     # of the meshes, for every variant
    raw_truth, truth0 = truth, truth[0]
    if variant == "noise_self":           # no template: frame 0's noisy points, measured against their own truth
        template, truth = None, noisy_template_truth(truth, faces)
    t0 = time.perf_counter()
    c0 = time.process_time()
    res = solver.register_sequence(template, data, params)
    total = time.perf_counter() - t0
    cpu = time.process_time() - c0
    refined = [errors(f.vertices, g, d) for f, g, d in zip(res.frames, truth, diags)]
    tracked = [errors(f.tracked_vertices, g, d) for f, g, d in zip(res.frames, truth, diags)]
    after_first = total - res.timings.get("first_frame", 0.0) - res.timings.get("urshape", 0.0)
    mesh0 = trimesh.Trimesh(truth0, faces, process=False)
    used = res.template_vertices if res.fused_template is None else res.fused_template
    tdist, tri, bary = template_surface_error(mesh0, used, faces)
    anchored_err = [errors(f.vertices, np.einsum("pk,pkd->pd", bary, v[faces[tri]]), d)
                    for f, v, d in zip(res.frames, raw_truth, diags)]
    row = {
        "sequence": name, "variant": variant + (f"/{texture}" if texture else ""), "frames": len(truth),
        "vertices": len(truth[0]), "cpu_seconds": cpu, "color": res.metrics()["color"],
        "stretch": res.metrics()["stretch"],
        "nodes": int(res.node_trajectories.shape[1]),
        "noise": noise if variant in ("noise", "noise_self") else 0.0,
        "frame_noise": res.frame_noise / diags[0],
        "frame_stiffness": res.frame_stiffness,
        "error_mean": float(np.mean(refined)), "error_max_frame": float(np.max(refined)),
        "error_first": refined[0], "error_last": refined[-1], "drift": drift(refined),
        "tracked_mean": float(np.mean(tracked)), "tracked_drift": drift(tracked),
        "fps_after_first": (len(truth) - 1) / after_first if after_first > 0 else float("inf"),
        "cpu_fps_after_first": (len(truth) - 1) / max(res.timings["cpu_total"] - res.timings["cpu_first_frame"], 1e-9),
        "tracking_fps": (len(truth) - 1) / max(res.timings.get("tracking", 0.0), 1e-9),
        "cpu_tracking_fps": (len(truth) - 1) / max(res.timings.get("cpu_tracking", 0.0), 1e-9),
        "seconds": total, "first_frame_seconds": res.timings.get("first_frame", 0.0),
        "refine_seconds": res.timings.get("refine", 0.0),
        "template_distance": 100.0 * tdist / diags[0], "fused": res.fused_template is not None,
        "error_anchored_mean": float(np.mean(anchored_err)),
        "fuse_seconds": res.timings.get("fuse", 0.0), "cpu_fuse_seconds": res.timings.get("cpu_fuse", 0.0),
        "per_frame": refined, "per_frame_tracked": tracked, "timings": res.timings,
        "load": os.getloadavg()[0],
    }
    if res.template_mesh_faces is not None:
        row.update(mesh_errors(mesh0, res.template_mesh_vertices, res.template_mesh_faces, diags[0]))
    if variant == "crop":
        cropped = [t for t in range(len(truth)) if t % CROP_EVERY == CROP_EVERY - 1]
        row["cropped_frames_refined"] = float(np.mean([refined[t] for t in cropped])) if cropped else None
        row["cropped_frames_tracked"] = float(np.mean([tracked[t] for t in cropped])) if cropped else None
    if pairwise:
        picks = sorted({len(truth) // 2, len(truth) - 1})
        pe, ps = [], []
        for t in picks:
            t1 = time.perf_counter()
            r = solver.register(data[0] if template is None else template, data[t], params.registration)
            ps.append(time.perf_counter() - t1)
            pe.append(errors(r.vertices, truth[t], diags[t]))
        row["pairwise_frames"] = picks
        row["pairwise_error"] = float(np.mean(pe))
        row["sequence_error_same_frames"] = float(np.mean([refined[t] for t in picks]))
        row["pairwise_seconds_per_frame"] = float(np.mean(ps))
    return row


def scaling(counts, methods):
    """Time one joint refinement pass (assembly + solve) against the frame count, on a bent bumpy bar."""
    from tests.solver.shapes import bend, bumpy_bar  # synthetic, generated in code
    bar = bumpy_bar(3)
    rows = []
    for count in counts:
        frames = [trimesh.Trimesh(bend(bar.vertices, 0.05 + 1.0 * t / max(count - 1, 1)), bar.faces, process=False)
                  for t in range(count)]
        for method in methods:
            if method == "direct" and count > 25:
                continue
            p = solver.SequenceParams(refine_iterations=1, refine_solver=method)
            res = solver.register_sequence(bar, frames, p)
            rows.append({"frames": count, "method": method, "nodes": int(res.node_trajectories.shape[1]),
                         "unknowns": 6 * count * int(res.node_trajectories.shape[1]),
                         "refine_pass_seconds": res.timings["refine"],
                         "linear_solve_seconds": res.timings.get("refine_linear_solve", 0.0),
                         "cg_iterations": res.timings.get("refine_cg_iterations", 0)})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def _crop_with_index(v, faces, fraction):
    """crop_mesh, plus the original index of each kept vertex."""
    cv, cf = crop_mesh(v, faces, fraction)
    d = np.asarray(CROP_DIRECTION) / np.linalg.norm(CROP_DIRECTION)
    keep = (v @ d) <= np.quantile(v @ d, 1.0 - fraction)
    used = np.zeros(len(v), dtype=bool)
    used[faces[keep[faces].all(axis=1)].ravel()] = True
    index = np.flatnonzero(used)
    assert np.allclose(v[index], cv)
    return cv, cf, index


def run_urshape(root, name, frames, params):
    """Frames 0, 3, 6, ... cropped by 30% (so the first frame is partial): the first frame as the template
    against the urshape. Every template point has a ground truth (the vertex it came from), so the error
    covers all template points; coverage = mean distance from each true vertex of a frame to the nearest
    registered template point (a template missing a part leaves that part uncovered)."""
    from scipy.spatial import cKDTree
    truth, faces = load_sequence(root, name, frames)
    data, index = [], []
    for t, v in enumerate(truth):
        if t % CROP_EVERY == 0:
            cv, cf, idx = _crop_with_index(v, faces, CROP)
        else:
            cv, cf, idx = v, faces, np.arange(len(v))
        data.append(trimesh.Trimesh(cv, cf, process=False))
        index.append(idx)
    rows = []
    for mode in ("first-frame", "urshape", "urshape-grown"):
        p = params.model_copy(update={"urshape": mode != "first-frame", "keep_tracking": False,
                                      "urshape_method": "grown" if mode == "urshape-grown" else "hierarchical"})
        t0 = time.perf_counter()
        res = solver.register_sequence(None, data, p)
        seconds = time.perf_counter() - t0
        origin = res.template_origin if res.template_origin is not None else np.stack(
            [np.zeros(len(index[0]), dtype=np.int64), np.arange(len(index[0]))], axis=1)
        original = np.array([index[f][v] for f, v in origin])
        errs, cover = [], []
        for f, g in zip(res.frames, truth):
            errs.append(errors(f.vertices, g[original]))
            diag = float(np.linalg.norm(g.max(0) - g.min(0)))
            d, _ = cKDTree(f.vertices).query(g)
            cover.append(float(100.0 * d.mean() / diag))
        rows.append({"sequence": name, "template": mode, "frames": len(truth), "template_points": len(original),
                     "error_mean": float(np.mean(errs)), "drift": drift(errs), "coverage_mean": float(np.mean(cover)),
                     "seconds": seconds, "urshape_seconds": res.timings.get("urshape", 0.0),
                     "per_frame": errs, "per_frame_coverage": cover})
        rows[-1].update(seam_errors(truth[0], faces, res.template_vertices, res.template_mesh_vertices,
                                    res.template_mesh_faces))
        if res.template_mesh_faces is not None:      # the urshape meshed, against frame 0's whole true surface
            mesh0 = trimesh.Trimesh(truth[0], faces, process=False)
            rows[-1].update(mesh_errors(mesh0, res.template_mesh_vertices, res.template_mesh_faces,
                                        float(np.linalg.norm(np.ptp(truth[0], axis=0)))))
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()
                          if not k.startswith("per_frame")}), flush=True)
    return rows


ORACLE_REPEATS = 4


def run_oracle(root, name, params, noise: float = NOISE, draws: int = 1) -> dict:
    """Where a noisy frame's energy has its minimum, started from the truth: the clean frames pinned to their ground
    truth by landmarks at every template vertex, then the noisy last frame ORACLE_REPEATS times without landmarks
    (tracking only, no causal priors, no extrapolation: each fit starts where the one before ended). The tracked
    error of the repeats settles at the noisy frame's minimum near the truth.

    With draws > 1 the last frame is drawn again with other samples and noise (seed 1000·d for draw d), each fit
    alike. The error of the draws' mean position (averaged_error), beside the draws' own errors (draw_errors),
    shows how much of the minimum's offset averaging over noise removes: it is an upper bound on the part that
    does not average out (it still holds the variance over the number of draws)."""
    truth, faces = load_sequence(root, name, None)
    clean = make_frames(truth, faces, "clean")
    template = trimesh.Trimesh(truth[0], faces, process=False)
    count, last = len(truth), len(truth) - 1
    points = np.full((count + ORACLE_REPEATS, len(truth[0]), 3), np.nan)
    points[:count] = np.stack(truth)
    oracle = params.model_copy(update={"keep_tracking": True, "refine_iterations": 0, "causal_prior": False,
                                       "extrapolate": False})
    diag = float(np.linalg.norm(np.ptp(truth[last], axis=0)))
    finals, draw_errors, repeats, pinned = [], [], [], None
    for d in range(draws):
        noisy = noisy_frame(truth[last], faces, 1000 * d, last, noise)
        res = solver.register_sequence(template, clean + [noisy] * ORACLE_REPEATS, oracle,
                                       landmarks=(np.arange(len(truth[0])), points))
        errs = [errors(f.tracked_vertices, truth[min(t, last)], diag) for t, f in enumerate(res.frames)]
        if d == 0:
            pinned, repeats = errs[last], errs[count:]
        finals.append(res.frames[-1].tracked_vertices)
        draw_errors.append(errs[-1])
    return {"sequence": name, "pinned_last": pinned, "repeats": repeats, "stiffness": oracle.frame_stiffness(),
            "draw_errors": draw_errors, "averaged_error": errors(np.mean(finals, axis=0), truth[last], diag)}


def markdown(rows) -> str:
    out = [("| sequence | variant | frames | verts | nodes | mean err % | tracked % | first / last / worst frame % | "
            "drift %/frame | cropped frames: refined / tracked % | frames/s after 1st | CPU frames/s after 1st | "
            "tracking frames/s: wall / CPU | load | pairwise % (frames) | sequence % same frames | pairwise s/frame | "
            "measured noise σ % / frame stiffness | template to true surface % | anchored err % | fuse s (CPU) |"),
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        crop = (f"{r['cropped_frames_refined']:.3f} / {r['cropped_frames_tracked']:.3f}"
                if r.get("cropped_frames_refined") is not None else "")
        pw = f"{r['pairwise_error']:.3f} ({','.join(map(str, r['pairwise_frames']))})" if "pairwise_error" in r else ""
        same = f"{r['sequence_error_same_frames']:.3f}" if "pairwise_error" in r else ""
        pws = f"{r['pairwise_seconds_per_frame']:.1f}" if "pairwise_error" in r else ""
        out.append(f"| {r['sequence']} | {r['variant']} | {r['frames']} | {r['vertices']} | {r['nodes']} | "
                   f"{r['error_mean']:.3f} | {r['tracked_mean']:.3f} | {r['error_first']:.3f} / {r['error_last']:.3f}"
                   f" / {r['error_max_frame']:.3f} | {r['drift']:+.4f} | {crop} | {r['fps_after_first']:.2f} | "
                   f"{r.get('cpu_fps_after_first', float('nan')):.2f} | {r.get('tracking_fps', float('nan')):.2f} / "
                   f"{r.get('cpu_tracking_fps', float('nan')):.2f} | "
                   f"{r.get('load', float('nan')):.1f} | "
                   f"{pw} | {same} | {pws} | {100 * r.get('frame_noise', float('nan')):.2f} / "
                   f"{r.get('frame_stiffness', float('nan')):.3f} | {r.get('template_distance', float('nan')):.3f}"
                   f"{' (fused)' if r.get('fused') else ''} | {r.get('error_anchored_mean', float('nan')):.3f} | "
                   f"{r.get('cpu_fuse_seconds', 0.0):.1f} |")
    return "\n".join(out)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    ap.add_argument("--sequences", default="crane,gallop,cow")
    ap.add_argument("--variants", default="clean,noise,crop")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames of each sequence")
    ap.add_argument("--noise", type=float, default=NOISE,
                    help="Gaussian noise of the noise and noise_self variants, x the diagonal per coordinate "
                         "(default %(default)s)")
    ap.add_argument("--no-pairwise", action="store_true", help="skip the independent pairwise baseline")
    ap.add_argument("--params", default=None, help="SequenceParams as JSON")
    ap.add_argument("--json", default=None, help="write the rows (with per-frame errors) here")
    ap.add_argument("--texture", nargs="?", const="tex", default=None, choices=("tex", "gain", "noise"),
                    help="paint the template with a procedural texture, carried to every frame by the ground truth; "
                         "'gain' / 'noise': the frames' colors also x 0.8 + 0.12 / with 5 %% color noise "
                         "(bench.color's variants)")
    ap.add_argument("--scaling", action="store_true", help="only the joint-solve time against the frame count")
    ap.add_argument("--scaling-frames", default="5,10,25,50,100")
    ap.add_argument("--urshape", action="store_true",
                    help="only the urshape study: first frame cropped; first-frame template against the urshape")
    ap.add_argument("--oracle", action="store_true",
                    help="only the noise floor: a noisy last frame fit again and again from its pinned ground truth")
    ap.add_argument("--oracle-draws", type=_positive, default=1,
                    help="with --oracle: fit this many draws of the noisy last frame and report the error of their "
                         "mean position (the part of the offset that averaging over noise does not remove)")
    args = ap.parse_args(argv)
    if args.scaling:
        rows = scaling([int(c) for c in args.scaling_frames.split(",")], ["pcg", "direct"])
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return
    root = Path(args.data)
    if not root.exists():
        print(f"no data at {root}: nothing to run")
        return
    params = solver.SequenceParams(**json.loads(args.params)) if args.params else solver.SequenceParams()
    params = params.model_copy(update={"keep_tracking": True})
    if args.oracle:
        draws = args.oracle_draws > 1
        print("| sequence | frame stiffness | pinned last frame % | noisy repeats % |"
              + (" each draw % | their mean position % |" if draws else ""))
        print("|---|---|---|---|" + ("---|---|" if draws else ""))
        for name in args.sequences.split(","):
            r = run_oracle(root, name, params, args.noise, args.oracle_draws)
            print(f"| {name} | {r['stiffness']:.2f} | {r['pinned_last']:.3f} | "
                  + " ".join(f"{e:.3f}" for e in r["repeats"]) + " |"
                  + (" " + " ".join(f"{e:.3f}" for e in r["draw_errors"]) + f" | {r['averaged_error']:.3f} |"
                     if draws else ""), flush=True)
        return
    if args.urshape:
        rows = [r for name in args.sequences.split(",") for r in run_urshape(root, name, args.frames, params)]
        print("| sequence | template | frames | template points | mean err % | drift %/frame | coverage % | s |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['sequence']} | {r['template']} | {r['frames']} | {r['template_points']} "
                  f"| {r['error_mean']:.3f}"
                  f" | {r['drift']:+.4f} | {r['coverage_mean']:.3f} | {r['seconds']:.1f} |")
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return
    print(f"# bench.sequences  cpus={os.cpu_count()}  load={os.getloadavg()[0]:.2f}  params={params.model_dump_json()}",
          flush=True)
    rows = []
    for name in args.sequences.split(","):
        for variant in args.variants.split(","):
            row = run_case(root, name, variant, args.frames, not args.no_pairwise, params, args.noise, args.texture)
            rows.append(row)
            brief = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()
                     if k not in ("per_frame", "per_frame_tracked", "timings", "color")}
            brief["color_used"] = row["color"]["used"]
            print(json.dumps(brief), flush=True)
            print("  per-frame %:", " ".join(f"{e:.3f}" for e in row["per_frame"]), flush=True)
            print("  tracked   %:", " ".join(f"{e:.3f}" for e in row["per_frame_tracked"]), flush=True)
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
