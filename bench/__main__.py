"""python -m bench: run the cases with every method, print Markdown, write JSON.

    python -m bench --quick                          # a few minutes
    python -m bench --json bench/results/full.json   # the full run
    python -m bench --scaling                        # add the scaling study (or --scaling-only)
    python -m bench --cases 'real/*' --methods ours,amberg
"""
from __future__ import annotations

import argparse
import atexit
import fnmatch
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import metrics, realdata, synthetic
from .machine import describe
from .methods import METHODS, MODEL_VARIANTS, Options
from .report import markdown, ratios, to_json
from .runner import run_isolated, warm_up

CHECKOUT = Path(__file__).resolve().parent.parent
DEFAULT_DATA = CHECKOUT.parent / "shared" / "data"

QUICK_CASES = [
    "synthetic/bend/same", "synthetic/bend/resampled", "synthetic/bend/noise", "synthetic/bend/outliers",
    "synthetic/bend/crop", "synthetic/twist/same", "synthetic/rbf/resampled", "synthetic/articulated/same",
    "synthetic/bunny/resampled", "real/cow/001-003", "real/faust/000-007-lm",
]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="small synthetic shapes and two real pairs; a few minutes on 2 cores")
    p.add_argument("--json", type=Path, default=None, help="write the machine-readable results here")
    p.add_argument("--markdown", type=Path, default=None, help="also write the Markdown here")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA,
                   help=f"folder of the real shapes (default: ../shared/data beside the checkout, {DEFAULT_DATA})")
    p.add_argument("--methods", default=",".join(m for m in METHODS if m not in MODEL_VARIANTS),
                   help=f"comma-separated subset of {','.join(METHODS)} (default: all but the model variants "
                        f"{','.join(MODEL_VARIANTS)})")
    p.add_argument("--cases", nargs="*", default=None,
                   help="glob patterns on case names, e.g. 'real/*' 'synthetic/bend/*' (default: all of the mode)")
    p.add_argument("--list", action="store_true", help="list the selected cases and exit")
    p.add_argument("--timeout", type=float, default=300.0, help="time cap per (case, method) run, seconds")
    p.add_argument("--cpd-max-points", type=int, default=None,
                   help="subsample cap per side for pycpd (default 2000, 1000 with --quick)")
    p.add_argument("--params", default=None,
                   help="JSON object of RegistrationParams fields added to every ours* method, "
                        "e.g. '{\"elastic_rigidity\": 0.3}'")
    p.add_argument("--solver-rev", default=None,
                   help="benchmark solver/ as committed at this git revision (default: the working tree, copied "
                        "at the start)")
    p.add_argument("--scaling", action="store_true", help="run the scaling study after the cases")
    p.add_argument("--scaling-only", action="store_true", help="run only the scaling study")
    return p.parse_args(argv)


def select_cases(args) -> tuple[dict, list[str]]:
    size = "small" if args.quick else "full"
    skipped = realdata.missing(args.data)
    data_dir = args.data if args.data.is_dir() else None
    builders = dict(synthetic.builders(size, data_dir))
    if data_dir is None:
        skipped.append("synthetic/bunny skipped: it needs stanford-scans/odedstein/bunny.obj from the data folder")
    else:
        builders.update(realdata.builders(args.data, full=not args.quick))
        skipped += [f"{k}: {v}" for k, v in realdata.SKIPPED.items()]
    if args.cases:
        if data_dir is not None:  # the variants are run only when named
            builders.update(realdata.variant_builders(args.data))
        chosen = {n: b for n, b in builders.items() if any(fnmatch.fnmatch(n, pat) for pat in args.cases)}
    elif args.quick:
        chosen = {n: builders[n] for n in QUICK_CASES if n in builders}
    else:
        chosen = builders
    return chosen, skipped


def snapshot_solver(rev: str | None = None) -> str | None:
    """Copy solver/ to a temporary folder that every worker imports from, and return its content hash.

    Others may edit solver/ while a run goes on; the snapshot keeps one version for the whole run.
    rev: take solver/ as committed at this git revision instead of the working tree.
    """
    src = CHECKOUT / "solver"
    if not src.is_dir():
        return None
    dest = Path(tempfile.mkdtemp(prefix="deformreg-bench-"))
    if rev:
        archive = subprocess.run(["git", "-C", str(CHECKOUT), "archive", rev, "solver"], capture_output=True,
                                 check=True).stdout
        import io
        import tarfile
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(dest)
    else:
        shutil.copytree(src, dest / "solver", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    digest = hashlib.sha256()
    for f in sorted((dest / "solver").rglob("*.py")):
        digest.update(f.relative_to(dest).as_posix().encode())
        digest.update(f.read_bytes())
    atexit.register(shutil.rmtree, dest, ignore_errors=True)
    sys.path.insert(0, str(dest))   # spawned workers inherit sys.path, so they import this copy
    return digest.hexdigest()[:12]


def code_version() -> str:
    def git(*a):
        return subprocess.run(["git", "-C", str(CHECKOUT), *a], capture_output=True, text=True).stdout.strip()
    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--", "solver")
    except OSError:
        return "unknown (git not available)"
    if not head:
        return "unknown (not a git checkout)"
    return f"git {head}" + (" with uncommitted changes in solver/" if dirty else " (solver/ clean)")


def main(argv=None) -> int:
    args = parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"unknown method(s): {', '.join(unknown)}; choose from {', '.join(METHODS)}", file=sys.stderr)
        return 2
    ours_params = tuple(sorted(json.loads(args.params).items())) if args.params else ()
    options = Options(cpd_max_points=args.cpd_max_points or (1000 if args.quick else 2000), ours_params=ours_params)
    chosen, skipped = select_cases(args)
    if args.list:
        for n in chosen:
            print(n)
        for s in skipped:
            print("skipped:", s)
        return 0
    for s in skipped:
        print("skipped:", s, file=sys.stderr)

    if args.solver_rev:
        args.solver_rev = subprocess.run(["git", "-C", str(CHECKOUT), "rev-parse", "--short", args.solver_rev],
                                         capture_output=True, text=True, check=True).stdout.strip()
    uses_solver = any(m.startswith("ours") for m in methods) or args.scaling or args.scaling_only
    snapshot = snapshot_solver(args.solver_rev) if uses_solver else None
    warm = warm_up() if uses_solver else None
    if warm is not None and warm[1] != "ok":
        print(f"warm-up {warm[1]}: the first run compiles the solver's kernels", file=sys.stderr)
    t_run = time.perf_counter()
    run = {
        "machine": describe(), "command": "python -m bench " + " ".join(sys.argv[1:] if argv is None else argv),
        "code": code_version() + (f"; solver/ snapshot sha256 {snapshot} taken at the start"
                                  + (f" from git {args.solver_rev}" if args.solver_rev else " from the working tree")
                                  + ", used by every run" if snapshot else ""), "methods": methods,
        "method_descriptions": {m: METHODS[m].description for m in methods},
        "options": {"timeout_s": args.timeout, "cpd_max_points": options.cpd_max_points,
                    "rigid_iterations": options.rigid_iterations, "quick": args.quick, "data": str(args.data),
                    "ours_params": dict(ours_params)},
        "skipped": skipped, "cases": [], "_records": [], "ratios": {}, "elapsed_s": 0.0,
        "warm_up_s": None if warm is None else warm[0], "warm_up": None if warm is None else warm[1],
    }
    run["method_descriptions"]["cpd"] = (
        f"pycpd DeformableRegistration, library defaults (alpha=2, beta=2, w=0, max 100 iterations), on a random "
        f"subsample of at most {options.cpd_max_points} points per side (pycpd is dense: memory and time grow with "
        f"M x N); both sides scaled by the target's mean and RMS radius (as CPD's cpd_normalize); the fitted field "
        f"v + G(v, Y_sub) W is evaluated at every source vertex") if "cpd" in methods else None
    run["method_descriptions"] = {k: v for k, v in run["method_descriptions"].items() if v}
    if not args.scaling_only:
        total = len(chosen) * len(methods)
        k = 0
        for name, build in chosen.items():
            try:
                case = build()
            except Exception as exc:  # a case that cannot be built is reported, not dropped silently
                run["skipped"].append(f"{name}: could not be built ({type(exc).__name__}: {exc})")
                print(f"case {name} could not be built: {exc}", file=sys.stderr)
                continue
            summary = case.summary()
            summary["initial"] = metrics.initial(case)
            run["cases"].append(summary)
            for m in methods:
                k += 1
                rec, vertices = run_isolated(case, m, options, args.timeout)
                if vertices is not None:
                    try:
                        rec.metrics = metrics.score(vertices, case)
                    except ValueError as exc:
                        rec.status, rec.reason = "FAILED", f"unusable result: {exc}"
                run["_records"].append(rec)
                shown = (f"mean {rec.metrics['mean']:.2f}% p95 {rec.metrics['p95']:.2f}%" if rec.status == "ok"
                         else rec.reason)
                wall = f"{rec.wall_s:.1f}s" if rec.wall_s is not None else "-"
                print(f"[{k}/{total}] {name:34s} {m:19s} {rec.status:6s} {wall:>7s} {shown}",
                      file=sys.stderr, flush=True)
            run["ratios"] = ratios(run["_records"])
            _save(run, args, t_run)
        baseline = [r.rss_before_mb for r in run["_records"] if r.rss_before_mb]
        run["baseline_rss_mb"] = sorted(baseline)[len(baseline) // 2] if baseline else None
    if args.scaling or args.scaling_only:
        from .scaling import run_scaling
        run["scaling"] = run_scaling(timeout_s=max(args.timeout, 300.0), quick=args.quick)
    _save(run, args, t_run)
    print(markdown(run))
    return 0


def _save(run: dict, args, t_run: float) -> None:
    run["elapsed_s"] = time.perf_counter() - t_run
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(to_json(run))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown(run))


if __name__ == "__main__":
    sys.exit(main())
