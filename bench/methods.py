"""Ours and the baselines, behind one call: `run(case, options) -> Output`.

Every method gets the same Case: the same source mesh, the same target (mesh or points) and, where
the case has them, the same landmarks. Nothing is tuned per case.

    ours     solver.register with default RegistrationParams
    ours-*   the same with one deformation model or robust kernel chosen, or the colors ignored (MODEL_VARIANTS;
             ours-nocolor for the textured cases of bench/color.py); `--params` adds
             overrides to every ours* method
    amberg   trimesh.registration.nricp_amberg, library defaults (use_faces=False for point targets)
    sumner   trimesh.registration.nricp_sumner, library defaults (use_faces=False for point targets)
    rigid    rigid ICP, Horn/Kabsch closed form on nearest neighbours (ours, below), landmark start
    cpd      pycpd DeformableRegistration, library defaults (alpha=2, beta=2, w=0, 100 iterations) on a
             random subsample of at most `cpd_max_points` of each side; both sides scaled by the
             target's mean and RMS radius as CPD's own cpd_normalize does; the fitted motion field
             v + G(v, Y_sub) W is then evaluated at every source vertex (CPD's own interpolant)
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .case import Case


@dataclass(frozen=True)
class Options:
    """Run-wide settings, the same for every case."""

    cpd_max_points: int = 2000
    rigid_iterations: int = 50
    seed: int = 0
    ours_params: tuple = ()
    """(field, value) pairs added to every ours* method's RegistrationParams (bench --params)."""


@dataclass
class Output:
    vertices: np.ndarray
    iterations: int | None
    details: dict = field(default_factory=dict)


# --- ours ---------------------------------------------------------------------------------------------

MODEL_VARIANTS: dict[str, dict] = {
    "ours-elastic": {"regularizer": "elastic"},
    "ours-tps": {"regularizer": "tps"},
    "ours-welsch": {"robust_kernel": "welsch"},
    "ours-gm": {"robust_kernel": "geman_mcclure"},
    "ours-elastic-welsch": {"regularizer": "elastic", "robust_kernel": "welsch"},
    "ours-per-point": {"per_point": "refine"},
    "ours-elastic-c2f": {"regularizer": "elastic", "coarse_levels": 1, "per_point": "refine"},
    "ours-nocolor": {"color_weight": 0.0},
}
"""Method name -> the RegistrationParams fields it sets (the rest are defaults)."""


def run_ours(case: Case, options: Options, fast: bool = False, overrides: dict | None = None) -> Output:
    import solver

    src = solver.validate_surface(case.source_vertices, case.source_faces, case.source_colors, name="source")
    tgt = solver.validate_surface(case.target_vertices, case.target_faces, case.target_colors, name="target")
    fields = {**(overrides or {}), **dict(options.ours_params)}
    params = solver.RegistrationParams.fast(**fields) if fast else solver.RegistrationParams(**fields)
    res = solver.register(src, tgt, params=params, landmarks=case.landmarks)
    return Output(np.asarray(res.vertices), int(res.iterations), {
        "converged": bool(res.converged),
        "num_nodes": int(res.num_nodes),
        "timings": {k: float(v) for k, v in res.timings.items()},
        "solver_file": solver.__file__,
        "global_matching": dict(getattr(res, "global_matching", {})),
        "stretch": dict(getattr(res, "stretch", {})),
    })


def run_ours_fast(case: Case, options: Options) -> Output:
    return run_ours(case, options, fast=True)


def _variant(overrides: dict) -> Callable[[Case, Options], Output]:
    def run(case: Case, options: Options) -> Output:
        return run_ours(case, options, overrides=overrides)
    return run


# --- trimesh ---------------------------------------------------------------------------------------------

def _trimesh_inputs(case: Case):
    import trimesh

    src = trimesh.Trimesh(case.source_vertices.copy(), case.source_faces.copy(), process=False)
    if case.target_kind == "mesh":
        tgt = trimesh.Trimesh(case.target_vertices.copy(), case.target_faces.copy(), process=False)
    else:
        tgt = trimesh.PointCloud(case.target_vertices.copy())
    kwargs = {"use_faces": case.target_kind == "mesh"}
    if case.landmarks is not None:
        kwargs["source_landmarks"] = case.landmarks[0].copy()
        kwargs["target_positions"] = case.landmarks[1].copy()
    return src, tgt, kwargs


def _run_nricp(fn, case: Case) -> Output:
    src, tgt, kwargs = _trimesh_inputs(case)
    records = fn(src, tgt, return_records=True, **kwargs)
    return Output(np.asarray(records[-1]), len(records) - 1, {"use_faces": kwargs["use_faces"]})


def run_amberg(case: Case, options: Options) -> Output:
    from trimesh.registration import nricp_amberg
    return _run_nricp(nricp_amberg, case)


def run_sumner(case: Case, options: Options) -> Output:
    from trimesh.registration import nricp_sumner
    return _run_nricp(nricp_sumner, case)


# --- rigid ICP --------------------------------------------------------------------------------------------

def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """R (3, 3), t (3,) minimizing sum w |R a + t - b|^2 (Horn 1987 / Kabsch, via SVD)."""
    w = np.ones(len(a)) if w is None else w
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    h = (a - ca).T @ ((b - cb) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def rigid_icp(source: np.ndarray, target: np.ndarray, landmarks=None, iterations: int = 50,
              tol: float = 1e-7) -> tuple[np.ndarray, int]:
    """Point-to-point ICP; pairs farther than 3x the median distance are dropped each step.

    Starts from the landmark fit when there are landmarks (3 or more), else from the identity.
    Returns the moved source (N, 3) and the steps taken.
    """
    tree = cKDTree(target)
    cur = source.copy()
    if landmarks is not None and len(landmarks[0]) >= 3:
        r, t = kabsch(source[landmarks[0]], landmarks[1])
        cur = source @ r.T + t
    prev = np.inf
    steps = 0
    for steps in range(1, iterations + 1):  # noqa: B007 (the steps taken are read after the loop)
        d, j = tree.query(cur, workers=-1)
        keep = d <= 3.0 * np.median(d) + 1e-12
        r, t = kabsch(cur[keep], target[j[keep]])
        cur = cur @ r.T + t
        err = float(np.mean(d[keep] ** 2))
        if abs(prev - err) <= tol * max(err, 1e-30):
            break
        prev = err
    return cur, steps


def run_rigid(case: Case, options: Options) -> Output:
    moved, steps = rigid_icp(case.source_vertices, case.target_vertices, case.landmarks, options.rigid_iterations)
    return Output(moved, steps)


# --- CPD --------------------------------------------------------------------------------------------------

def _gaussian_apply(points: np.ndarray, centers: np.ndarray, weights: np.ndarray, beta: float,
                    chunk: int = 4096) -> np.ndarray:
    """G(points, centers) @ weights with G_ij = exp(-|p_i - c_j|^2 / (2 beta^2)), in chunks."""
    out = np.empty((len(points), weights.shape[1]))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        d2 = ((p[:, None, :] - centers[None, :, :]) ** 2).sum(-1)
        out[s:s + chunk] = np.exp(-d2 / (2.0 * beta**2)) @ weights
    return out


def run_cpd(case: Case, options: Options) -> Output:
    from pycpd import DeformableRegistration

    rng = np.random.default_rng(options.seed)
    cap = options.cpd_max_points
    src, tgt = case.source_vertices, case.target_vertices
    si = np.sort(rng.choice(len(src), cap, replace=False)) if len(src) > cap else np.arange(len(src))
    ti = np.sort(rng.choice(len(tgt), cap, replace=False)) if len(tgt) > cap else np.arange(len(tgt))
    center = tgt.mean(axis=0)
    scale = float(np.sqrt(((tgt - center) ** 2).sum(axis=1).mean()))
    y = (src[si] - center) / scale
    x = (tgt[ti] - center) / scale
    reg = DeformableRegistration(X=x, Y=y)
    reg.register()
    moved = (src - center) / scale
    moved = moved + _gaussian_apply(moved, y, reg.W, reg.beta)
    return Output(moved * scale + center, int(reg.iteration), {
        "source_points_used": int(len(si)), "target_points_used": int(len(ti)),
        "sigma2": float(reg.sigma2),
    })


@dataclass(frozen=True)
class Method:
    name: str
    run: Callable[[Case, Options], Output]
    description: str


METHODS: dict[str, Method] = {m.name: m for m in [
    Method("ours", run_ours, "deformreg solver.register, default parameters"),
    Method("ours-fast", run_ours_fast,
           "deformreg solver.register with RegistrationParams.fast(), the same for every case"),
    *[Method(name, _variant(fields), "deformreg solver.register with "
             + ", ".join(f"{k}={v!r}" for k, v in fields.items()) + ", other parameters default")
      for name, fields in MODEL_VARIANTS.items()],
    Method("amberg", run_amberg, "trimesh.registration.nricp_amberg, library defaults"),
    Method("sumner", run_sumner, "trimesh.registration.nricp_sumner, library defaults"),
    Method("cpd", run_cpd, "pycpd DeformableRegistration, defaults, subsampled (see notes)"),
    Method("rigid", run_rigid, "rigid ICP (Kabsch), landmark start when available"),
]}
