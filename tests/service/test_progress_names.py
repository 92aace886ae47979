"""Progress records name their stage and count iterations from 1: solver.Progress.stage_name, the API's
progress fields (stage_name, level, num_levels, phase)."""
from __future__ import annotations

import math

import trimesh

import solver

from .helpers import FAST, sphere, squashed, submit, upload_pair, wait_for


def test_stage_names_count_from_one():
    P = solver.Progress
    assert P("rigid", 0, 5, 12, math.nan, 0.05).stage_name == "rigid"
    assert P("deform", 2, 5, 1, 1.0, 0.3, level=0, num_levels=2).stage_name == "level 1/2, stiffness stage 3/5"
    assert P("deform", 0, 3, 4, 1.0, 0.3).stage_name == "stiffness stage 1/3"          # one level: not named
    assert P("global", 0, 1, 1, math.nan, 0.7).stage_name == "global check"
    assert P("deform", 0, 5, 1, 1.0, 0.8, level=1, num_levels=2, phase="guided").stage_name == \
        "guided solve, level 2/2, stiffness stage 1/5"
    assert P("deform", 1, 2, 1, 1.0, 0.9, level=1, num_levels=2, phase="polish").stage_name == \
        "polish, stiffness stage 2/2"
    assert P("finalize", 4, 5, 40, 1.0, 1.0).stage_name == "finalize"


def test_a_solve_reports_named_one_based_steps():
    bar = trimesh.creation.icosphere(3)
    seen: list[solver.Progress] = []
    solver.register(bar, squashed(bar), {"stiffness_stages": 3, "max_iterations": 4, "coarse_levels": 1},
                    progress=seen.append)
    deform = [p for p in seen if p.stage == "deform"]
    assert seen[0].stage == "rigid" and seen[0].iteration >= 1 and seen[-1].stage == "finalize"
    assert all(1 <= p.iteration <= 4 for p in deform)
    assert min(p.iteration for p in deform) == 1
    assert {p.num_levels for p in deform} == {2}
    names = list(dict.fromkeys(p.stage_name for p in deform if not p.phase))
    assert names[0] == "level 1/2, stiffness stage 1/2" and names[-1] == "level 2/2, stiffness stage 3/3", names
    assert "global check" in [p.stage_name for p in seen]


def test_the_api_shows_the_stage_name(shared_server):
    with shared_server.client() as c:
        src, tgt = upload_pair(c, sphere(), squashed(sphere()))
        job = wait_for(c, submit(c, src, tgt, FAST)["id"])
        p = job["progress"]
        assert p["stage"] == "finalize" and p["stage_name"] == "finalize" and p["iteration"] >= 1
        assert p["num_levels"] >= 1 and p["phase"] == ""


def test_sequence_stage_names_count_from_one():
    S = solver.SequenceProgress
    assert S("urshape", 0, 4, 3, 1.0, 0.0).stage_name == "building the urshape"
    assert S("first", 0, 4, 2, 1.0, 0.05, pair_stage="level 1/2, stiffness stage 3/5").stage_name == \
        "first frame, level 1/2, stiffness stage 3/5"
    assert S("first", 0, 4, 2, 1.0, 0.05).stage_name == "first frame"
    assert S("track", 1, 4, 7, 1.0, 0.3).stage_name == "tracking frame 2/4"
    assert S("refine", 0, 4, 1, 1.0, 0.7, num_passes=10).stage_name == "refinement pass 1/10"
    assert S("fuse", 3, 4, 0, 1.0, 0.95).stage_name == "fusing the template"
    assert S("finalize", 3, 4, 0, 1.0, 1.0).stage_name == "finalize"
