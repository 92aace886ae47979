"""The Markdown tables on stdout and the JSON file.

Ratios are ours / theirs, per case where both ran: time < 1 means ours is faster, error < 1 means
ours is more accurate. The summary row is the geometric mean over those cases.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict

from .formatting import number, seconds
from .runner import RunRecord
from .scaling import markdown as scaling_markdown

METRIC_COLUMNS = [("mean", "mean %"), ("p95", "p95 %"), ("under_1", "<1% share"), ("under_5", "<5% share"),
                  ("chamfer", "chamfer %"), ("flipped", "flipped %")]


def results_table(cases: list[dict], records: list[RunRecord]) -> str:
    head = (["case", "V / target", "method"] + [h for _, h in METRIC_COLUMNS]
            + ["time s", "cpu s", "load", "peak MB", "iters"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_case: dict[str, list[RunRecord]] = {}
    for r in records:
        by_case.setdefault(r.case, []).append(r)
    for c in cases:
        size = f"{c['source_vertices']} / {c['target_points']} {c['target_kind']}"
        if c["landmarks"]:
            size += f", {c['landmarks']} lm"
        start = c.get("initial", {})
        lines.append("| " + " | ".join([c["name"], size, "(start)"] + [number(start.get(k)) for k, _ in METRIC_COLUMNS]
                                       + ["", "", "", "", ""]) + " |")
        for r in by_case.get(c["name"], []):
            if r.status != "ok":
                cells = [f"**FAILED**: {r.reason}"] + [""] * (len(METRIC_COLUMNS) - 1)
                lines.append("| " + " | ".join(["", "", r.method] + cells + [seconds(r.wall_s), "", "", "", ""]) + " |")
                continue
            cells = [number(r.metrics.get(k)) for k, _ in METRIC_COLUMNS]
            lines.append("| " + " | ".join(["", "", r.method] + cells
                                           + [seconds(r.wall_s), seconds(r.cpu_s), number(r.load_1min, 1),
                                              number(r.peak_rss_mb, 0), number(r.iterations)]) + " |")
    return "\n".join(lines)


def ratios(records: list[RunRecord], ours: str = "ours") -> dict:
    """{other: {"per_case": {case: {"time": x, "mean_error": y}}, "geomean_time", "geomean_error", ...}}."""
    ok = {(r.case, r.method): r for r in records if r.status == "ok"}
    others = sorted({r.method for r in records if r.method != ours}, key=_method_order)
    out = {}
    for other in others:
        per = {}
        for (case, method), r in ok.items():
            if method != other or (case, ours) not in ok:
                continue
            mine = ok[(case, ours)]
            t = mine.wall_s / r.wall_s if r.wall_s else math.inf
            e = mine.metrics["mean"] / r.metrics["mean"] if r.metrics["mean"] > 0 else math.inf
            c = mine.cpu_s / r.cpu_s if (mine.cpu_s is not None and r.cpu_s) else None
            per[case] = {"time": t, "cpu": c, "mean_error": e}
        finite_t = [v["time"] for v in per.values() if 0 < v["time"] < math.inf]
        finite_e = [v["mean_error"] for v in per.values() if 0 < v["mean_error"] < math.inf]
        out[other] = {
            "per_case": per,
            "geomean_time": _geomean(finite_t),
            "geomean_error": _geomean(finite_e),
            "cases_both_ran": len(per),
            "ours_faster": sum(v["time"] < 1 for v in per.values()),
            "ours_more_accurate": sum(v["mean_error"] < 1 for v in per.values()),
        }
    return out


def _geomean(xs):
    return math.exp(sum(math.log(x) for x in xs) / len(xs)) if xs else None


def _method_order(name: str) -> tuple:
    order = ["ours", "amberg", "sumner", "cpd", "rigid"]
    return (order.index(name) if name in order else len(order), name)


def ratio_table(cases: list[dict], rat: dict) -> str:
    others = list(rat)
    if not others:
        return "(no baseline ran beside ours)"
    head = ["case"] + [f"{o} {k}" for o in others for k in ("time", "error")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        cells = [c["name"]]
        for o in others:
            v = rat[o]["per_case"].get(c["name"])
            cells += ["-", "-"] if v is None else [number(v["time"]), number(v["mean_error"])]
        lines.append("| " + " | ".join(cells) + " |")
    cells = ["**geometric mean**"]
    for o in others:
        cells += [number(rat[o]["geomean_time"]), number(rat[o]["geomean_error"])]
    lines.append("| " + " | ".join(cells) + " |")
    cells = ["ours faster / more accurate in"]
    for o in others:
        n = rat[o]["cases_both_ran"]
        cells += [f"{rat[o]['ours_faster']}/{n}", f"{rat[o]['ours_more_accurate']}/{n}"]
    lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_table(cases: list[dict], records: list[RunRecord]) -> str:
    """Per group and method: cases run, failures, median of mean error, worst mean error, total time."""
    group_of = {c["name"]: c["group"] for c in cases}
    groups = sorted({c["group"] for c in cases})
    methods = sorted({r.method for r in records}, key=_method_order)
    head = ["group", "method", "ran", "FAILED", "median mean %", "worst mean %", "median p95 %",
            "median <1% share", "total time s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in groups:
        for m in methods:
            rs = [r for r in records if r.method == m and group_of.get(r.case) == g]
            if not rs:
                continue
            ok = [r for r in rs if r.status == "ok"]
            med = lambda k, ok=ok: _median([r.metrics[k] for r in ok])  # noqa: E731
            worst = max((r.metrics["mean"] for r in ok), default=None)
            lines.append("| " + " | ".join([
                g, m, str(len(ok)), str(len(rs) - len(ok)), number(med("mean")), number(worst), number(med("p95")),
                number(med("under_1")), seconds(sum(r.wall_s for r in ok)) if ok else "-"]) + " |")
    return "\n".join(lines)


def model_table(cases: list[dict], records: list[RunRecord]) -> str:
    """Case x ours* method: mean % (p95 %), the best mean per case in bold."""
    methods = sorted({r.method for r in records if r.method.startswith("ours")}, key=_method_order)
    ok = {(r.case, r.method): r for r in records if r.status == "ok"}
    lines = ["| case | " + " | ".join(methods) + " |", "|" + "---|" * (len(methods) + 1)]
    for c in cases:
        means = {m: ok[(c["name"], m)].metrics["mean"] for m in methods if (c["name"], m) in ok}
        best = min(means.values(), default=None)
        cells = []
        for m in methods:
            if m not in means:
                cells.append("FAILED" if any(r.case == c["name"] and r.method == m for r in records) else "-")
                continue
            cell = f"{number(means[m])} ({number(ok[(c['name'], m)].metrics['p95'])})"
            cells.append(f"**{cell}**" if means[m] == best else cell)
        lines.append("| " + " | ".join([c["name"]] + cells) + " |")
    return "\n".join(lines)


def _median(xs):
    xs = sorted(xs)
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def markdown(run: dict) -> str:
    from .machine import one_line
    parts = [
        "# deformreg benchmark",
        "",
        f"- **When and where**: {one_line(run['machine'])}",
        f"- **Command**: `{run['command']}`",
        f"- **Code**: {run['code']}",
        f"- **Run time**: {run['elapsed_s']:.0f} s for {len(run['cases'])} cases x {len(run['methods'])} methods"
        + (f", after a {run['warm_up_s']:.0f} s warm-up that compiles the solver's kernels (untimed)"
           if run.get("warm_up") == "ok" else ""),
        "- Errors are in % of the target's bbox diagonal (the full, clean target's for cropped and partial "
        "targets): per source vertex, the distance from its registered position to its true one. "
        "`<1% share` is the % of vertices with an error under 1% of the diagonal. Chamfer: symmetric mean "
        "nearest-neighbour distance between registered vertices and target points. Flipped: % of triangles "
        "whose normal opposes the ground truth's. `(start)` is the undeformed source.",
        "- Time: perf_counter around the method call only, in a fresh spawned process per (case, method), "
        "one at a time. Peak MB: that process's ru_maxrss (includes about "
        f"{run.get('baseline_rss_mb') or 0:.0f} MB of interpreter and libraries, the same for every method). "
        f"Time cap {run['options']['timeout_s']:.0f} s per run. cpu s: user+system CPU seconds of the call "
        "(above the wall time when it uses both cores). load: the machine's 1-minute load average when the "
        "call started; other work on this machine (above 1-2 on 2 cores) slows wall times down.",
        "",
    ]
    for m, d in run["method_descriptions"].items():
        parts.append(f"- `{m}`: {d}")
    parts.append("")
    if run["skipped"]:
        parts += ["Skipped:", ""] + [f"- {s}" for s in run["skipped"]] + [""]
    if run["cases"]:
        parts += ["## Results", "", results_table(run["cases"], run["_records"]), ""]
        parts += ["## Ours / theirs (time ratio, mean-error ratio; below 1 is better for ours)", "",
                  ratio_table(run["cases"], run["ratios"]), ""]
        parts += ["## Summary per group", "", summary_table(run["cases"], run["_records"]), ""]
        if sum(m.startswith("ours") for m in run["methods"]) > 1:
            parts += ["## Deformation models and kernels: mean % (p95 %) per case, best in bold", "",
                      model_table(run["cases"], run["_records"]), ""]
    if run.get("scaling"):
        parts += [scaling_markdown(run["scaling"]), ""]
    return "\n".join(parts)


def to_json(run: dict) -> str:
    data = {k: v for k, v in run.items() if not k.startswith("_")}
    data["results"] = [asdict(r) for r in run["_records"]]
    return json.dumps(_clean(data), indent=1, default=_default, allow_nan=False)


def _clean(x):
    """NaN and infinity become null, so the file is strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _default(x):
    import numpy as np
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serializable: {type(x).__name__}")
