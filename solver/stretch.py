"""The stretch pass: after an ARAP solve, the softest stages again with the elastic model (affine nodes), from its
result; kept when it explains the target clearly better.

ARAP (robust ARAP more so) charges stretch like bending, so where the shape itself stretches (an elastic cow, skin
over a growing neck, two people of different build) it leaves parts of the target uncovered or slides the surface
to cover them. Whether the shape stretches is not known beforehand, and a stretchy model from the start lets limbs
stretch onto the wrong part on large poses. So the pass starts from the ARAP result, which has the pose, lets the
stiffness stages from stretch_stages before the end run again with affine nodes at a moderate rigidity
(stretch_rigidity: stretch costs that fraction of what ARAP charges), and compares the two results by the coverage
score of the global matching step (solver.global_matching.coverage_scores: the target's distance to each surface
beyond its noise floor, what neither explains left out). Extra freedom that only slides an articulated shape along
itself covers no more of the target (measured over the benchmark's 43 pairs: 1.0-1.6x ARAP's score on the gallop,
horse and centaur pairs, 1.05-1.9x on the synthetic elbow); a real stretch leaves target parts that only the elastic
result reaches (0.40x and 0.55x on the elastic cow's frames 1-3 and 2-8, bench/ACCURACY.md).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .affine import AffineNodeTransforms
from .global_matching import coverage_scores
from .graph import DeformationGraph
from .params import RegistrationParams
from .pipeline import Solve, deform_level, level_schedule
from .progress import scaled
from .reused_factor import StageFactors
from .source import PreparedSource
from .target import PreparedTarget

STRETCH_MARGIN = 0.8
"""The elastic refinement is kept when its coverage score is below this x the ARAP result's (the global matching's
GUIDED_MARGIN). Measured over the benchmark's 43 pairs: kept at 0.08-0.63, better on every one (the cow pairs 1-3
and 2-8, the crane, the partial target, FAUST's two people, the smoothly warped and cropped synthetic shapes); at
0.86 and above no better or worse (FAUST 0-7 with landmarks, the noisy synthetic clouds, the articulated shapes),
but the cow 5-8 (0.95, 0.36 -> 0.33 %)."""

GEOMETRIC_RETRY = True
"""A refinement that carried the photometric term and was not kept is tried once more without it. Far from the
truth (an ARAP result 4-5 % off on the stretching cow 2-8 as a colored point cloud) the color residuals point past
their texture features and hold the surface where it is, so the colored refinement covers the target no better
(1.11x ARAP's score) while the geometric one does (0.67x): measured on bench/color.py's textured pairs, cow 2-8
points 4.45 -> 2.27 %, the bunny as points 0.402 -> 0.326 %, the other 18 variants the same (bench/COLOR.md)."""

COLORED_POLISH = True
"""A colored refinement that is kept runs once more, with the colors, from its own result (its stages again), and
that polish is kept when it covers the target no worse (its coverage score, measured beside the refinement's, at
most the refinement's). From the first refinement's result, nearer the truth, the color residuals pin more of where
the stretched surface slides. Measured on bench/color.py's textured cow 2-8, seeds 7, 11, 12, 13: tex 0.694 / 0.791
/ 0.525 / 0.404 -> 0.422 / 0.389 / 0.317 / 0.359 %; seed 7 gain 0.541 -> 0.421, color noise 0.744 -> 0.385; points
1.864 / 1.701 -> 1.652 / 1.455 on seeds 11 and 13 (on seeds 7 and 12 the polish scores 1.20x and 1.15x the
refinement and is not kept: with it 1.646 / 1.122 against 1.953 / 0.980); of the other 40 colored runs 38 the same,
cow 5-8 noise 0.298 -> 0.294 and cow 5-8 tex seed 12 0.205 -> 0.208 (bench/COLOR.md, last section).

Tried instead: the refinement on the geometry alone first, the colors polishing it only when it is kept (one
refinement instead of two where nothing stretches): on seed 7 better on three of the cow 2-8's four variants and
worse with color noise, but on other textures the geometric refinement
from a colored ARAP result missed the stretch (cow 2-8 tex seed 12: 2.007 % against 0.525) or the polish was not
kept (points seed 13: 2.700 against 1.701)."""

STRETCH_CG_TOLERANCE = 1e-3
"""The refinement's linear solves stop at ‖r‖ ≤ this x ‖b‖ (conjugate gradients on a reused factor; the other
solves use REUSE_TOLERANCE, 1e-4): measured on the cow pairs, the crane, the partial target, FAUST 7-17 and
jumping d07, the same errors to 0.001 % and a third less time in the refinement's linear solves."""


def stretch_pass(src: PreparedSource, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
                 params: RegistrationParams, arap: Solve, progress) -> tuple[Solve, dict]:
    """Refine the ARAP solve `arap` with the elastic model over its last params.stretch_stages stages (on the finest
    graph); keep whichever covers the target better by STRETCH_MARGIN. When the refinement carried the photometric
    term and is not kept, it runs again without it (the geometry alone; see GEOMETRIC_RETRY), kept by the same test;
    when it carried the term and is kept, it is polished with it once more (COLORED_POLISH).

    Returns the solve kept and a report: kept ("arap" or "elastic"), iterations (the refinement's steps, with its
    polish's when that is kept), the two coverage scores (score_arap, score_elastic: the refinement kept, before any
    polish, else the last one tried) and their noise scale, the graph's edge strain (the 90th percentile of
    |log(deformed length / rest length)| over its edges) of the ARAP solve and of the refinement kept, after any
    polish (strain_arap, strain_elastic), and colors (whether the refinement reported used the photometric term;
    with the retry, colored_ratio and colored_iterations: the colored refinement's score over ARAP's and its steps;
    with the polish, polish_ratio (its score over the refinement's), polish_iterations and polished (whether it was
    kept); the registration's color report stays the ARAP solve's unless a colored refinement is kept)."""
    level = len(graphs) - 1
    graph = graphs[level]
    schedule = level_schedule(params, level, len(graphs))
    stages = min(params.stretch_stages, len(schedule))
    skipped = len(schedule) - stages
    elastic = params.model_copy(update={
        "regularizer": "elastic", "elastic_rigidity_start": params.stretch_rigidity,
        "elastic_rigidity": params.stretch_rigidity,
        # the landmarks' weight as it would be at the first stage refined
        "landmark_weight": params.landmark_weight * (0.5**skipped if params.landmark_decay else 1.0)})
    arap_surface = arap.transforms.apply(src.points, graph.point_nodes, graph.point_weights)

    def refine(model: RegistrationParams, initial: AffineNodeTransforms, reference: np.ndarray, start: float,
               end: float):
        """The refinement from `initial`, its surface (N, 3), and the coverage scores of `reference` (N, 3) and of
        that surface, measured together, with their noise scale."""
        refined = deform_level(src, tgt, graph, initial, landmarks, model,
                               scaled(progress, start, end, phase="stretch"), level, len(graphs), schedule[skipped:],
                               factors=StageFactors(shared=True, tolerance=STRETCH_CG_TOLERANCE))
        surface = refined.transforms.apply(src.points, graph.point_nodes, graph.point_weights)
        (score_reference, score_refined), noise = coverage_scores(tgt, src.faces, [reference, surface])
        return refined, surface, score_reference, score_refined, noise

    colored = bool(arap.color.get("used"))
    candidate, surface, score_arap, score_elastic, noise = refine(
        elastic, AffineNodeTransforms.from_rigid(arap.transforms), arap_surface, 0.0, 0.5 if colored else 1.0)
    keep = score_elastic < STRETCH_MARGIN * score_arap
    timings = {**arap.timings, **{"stretch_" + key: value for key, value in candidate.timings.items()}}
    report = {"colors": bool(candidate.color.get("used"))}
    if keep and colored and report["colors"] and COLORED_POLISH:
        polished, _, score_before, score_polished, _ = refine(elastic, candidate.transforms, surface, 0.5, 1.0)
        timings.update({"stretch_polish_" + key: value for key, value in polished.timings.items()})
        report.update(polish_ratio=score_polished / max(score_before, 1e-300), polish_iterations=polished.iterations,
                      polished=score_polished <= score_before)
        if report["polished"]:
            candidate = candidate.then(polished)
    elif not keep and colored and report["colors"] and GEOMETRIC_RETRY:
        report.update(colored_ratio=score_elastic / max(score_arap, 1e-300), colored_iterations=candidate.iterations)
        candidate, _, score_arap, score_elastic, noise = refine(elastic.model_copy(update={"color_weight": 0.0}),
                                                                AffineNodeTransforms.from_rigid(arap.transforms),
                                                                arap_surface, 0.5, 1.0)
        timings.update({"stretch_geometric_" + key: value for key, value in candidate.timings.items()})
        keep, report["colors"] = score_elastic < STRETCH_MARGIN * score_arap, False
    report.update({"kept": "elastic" if keep else "arap", "iterations": candidate.iterations,
                   "score_arap": score_arap, "score_elastic": score_elastic, "noise_scale": noise,
                   "strain_arap": edge_strain(graph, arap.transforms),
                   "strain_elastic": edge_strain(graph, candidate.transforms)})
    kept = arap.then(candidate) if keep else arap     # its timings are the ones gathered above
    return replace(kept, timings=timings), report


def edge_strain(graph: DeformationGraph, transforms) -> float:
    """The 90th percentile over the graph's edges of |log(l' / l)|, l and l' an edge's length between the rest and
    the deformed node positions (0 for an isometry of the nodes; 0.1 when a tenth of the edges change by over
    10 %)."""
    j, k = graph.edges[:, 0], graph.edges[:, 1]
    rest = np.linalg.norm(graph.nodes[k] - graph.nodes[j], axis=1)
    moved = graph.nodes + transforms.translations
    length = np.linalg.norm(moved[k] - moved[j], axis=1)
    ok = (rest > 0) & (length > 0)
    if not ok.any():
        return 0.0
    return float(np.percentile(np.abs(np.log(length[ok] / rest[ok])), 90))
