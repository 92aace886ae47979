"""A crash at any moment loses no accepted job: a few rounds of the randomized kill drill (see chaos.py).

The long run is `python -m bench.service_crash --rounds 50`.
"""
from __future__ import annotations

from .chaos import run_drill


def test_random_kills_lose_no_accepted_job(tmp_path):
    (tmp_path / "data").mkdir()
    report = run_drill(tmp_path / "data", tmp_path, rounds=3, seed=1, clients=1, max_kill_delay_s=2.0,
                        pause_s=0.3, final_timeout_s=120)
    print(report.summary())
    assert report.kills == 3 and report.accepted_jobs > 0 and report.accepted_geometries > 0
    assert report.lost_jobs == [] and report.lost_geometries == []
    assert report.not_succeeded == {}
    assert report.torn_results == []
