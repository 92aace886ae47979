"""The service's crash drill, many rounds: python -m bench.service_crash [--rounds 50] [--seed 0]

Kills the service (SIGKILL) at random moments while clients upload and submit, restarts it on
the same data directory, and at the end checks that every accepted geometry and job is there,
every job succeeded and every result matches its committed ETag. Exit status 1 when anything
was lost. The bounded version runs in pytest (tests/service/test_crash_drill.py).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from tests.service.chaos import run_drill


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.service_crash")
    ap.add_argument("--rounds", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-kill-delay", type=float, default=3.0, help="seconds; each kill comes at uniform(0.05, this)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="deformreg-crash-") as tmp:
        data = Path(tmp) / "data"
        data.mkdir()
        report = run_drill(data, Path(tmp), rounds=args.rounds, seed=args.seed, clients=args.clients,
                           workers=args.workers, max_kill_delay_s=args.max_kill_delay, final_timeout_s=900)
    print(report.summary())
    for name in ("lost_jobs", "lost_geometries", "not_succeeded", "torn_results"):
        if getattr(report, name):
            print(f"{name}: {getattr(report, name)}")
    bad = report.lost_jobs or report.lost_geometries or report.not_succeeded or report.torn_results
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
