"""Registration parameters: one pydantic model shared by the library, the CLI and the HTTP API.

Lengths are fractions of the source's bounding-box diagonal, so defaults work at any scale.
"""
from __future__ import annotations

from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, model_validator


def coerce_params(params, model: type[BaseModel]):
    """`params` as an instance of `model`: None gives the defaults, a dict is validated, an instance passes."""
    if params is None:
        return model()
    if isinstance(params, model):
        return params
    if isinstance(params, dict):
        return model(**params)
    raise TypeError(f"params must be a {model.__name__}, a dict or None")


class Section(NamedTuple):
    """A titled group of parameter fields, in the order they are declared."""

    name: str
    title: str
    fields: tuple[str, ...]


def sectioned_schema(sections: tuple[Section, ...]):
    """A pydantic `json_schema_extra` hook: each property gets `x-section` (its group's name) and the model
    `x-sections` (name, title and fields of each group), so the schema and the generated docs show the groups
    while the JSON keys stay flat."""
    def add_sections(schema: dict) -> None:
        properties = schema.get("properties", {})
        for section in sections:
            for name in section.fields:
                properties[name]["x-section"] = section.name
        schema["x-sections"] = [{"name": s.name, "title": s.title, "fields": list(s.fields)} for s in sections]
    return add_sections


REGISTRATION_SECTIONS = (
    Section("rigid", "Rigid pre-alignment", ("rigid_prealign", "rigid_iterations", "rigid_orientation_search")),
    Section("graph", "Deformation graph (the subspace)",
            ("node_spacing", "node_count", "coarse_levels", "per_point", "per_point_max_points", "blend_neighbors")),
    Section("matching", "Matching and rejection",
            ("normal_neighbors", "point_to_plane_weight", "point_to_point_weight", "symmetric_weight",
             "surface_projection", "max_distance", "max_distance_median_factor", "max_normal_angle",
             "reject_boundary", "reject_many_to_one", "max_data_points", "max_target_points")),
    Section("robust", "Robust data term", ("robust_kernel", "robust_scale_start", "robust_scale_end")),
    Section("model", "Deformation model",
            ("regularizer", "elastic_rigidity_start", "elastic_rigidity", "arap_robust_strain", "stretch_refinement",
             "stretch_stages", "stretch_rigidity")),
    Section("schedule", "Stiffness schedule and landmarks",
            ("stiffness_start", "stiffness_end", "stiffness_stages", "landmark_weight", "landmark_decay")),
    Section("color", "Colors (photometric term)",
            ("color_weight", "color_mode", "color_max_stiffness", "color_normalize", "color_kernel_scale",
             "color_match_scale")),
    Section("global_matching", "Global matching", ("global_matching", "guided_polish_stages", "color_guides")),
    Section("optimizer", "Optimizer", ("max_iterations", "tolerance", "motion_tolerance")),
)
"""RegistrationParams' fields by group; tests check that every field is in exactly one, in declaration order."""


class RegistrationParams(BaseModel):
    """How to deform the source onto the target. Every field has a default that works untuned.

    The fields are flat (JSON keys like `node_spacing`) and grouped in REGISTRATION_SECTIONS: rigid pre-alignment,
    deformation graph, matching and rejection, robust data term, deformation model, stiffness schedule and
    landmarks, colors, global matching, optimizer.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, json_schema_extra=sectioned_schema(REGISTRATION_SECTIONS))

    # --- rigid pre-alignment ---------------------------------------------------
    rigid_prealign: bool = Field(True, description="Run rigid ICP (Horn's closed form) before deforming.")
    rigid_iterations: int = Field(30, ge=0, le=500, description="Rigid ICP steps.")
    rigid_orientation_search: bool = Field(
        True, description="Without landmarks, also start the rigid ICP from orientations spread over all rotations "
                          "and from local-descriptor matches (RANSAC), and keep another orientation when local shape "
                          "agrees with it clearly better than with the one given: finds a target turned by any "
                          "angle. Reported in metrics()['orientation'].")

    # --- deformation graph (the subspace) --------------------------------------
    node_spacing: float = Field(
        0.03, gt=0.0, le=1.0,
        description="Distance between deformation-graph nodes, as a fraction of the source diagonal.")
    node_count: int | None = Field(
        None, ge=4, le=20000,
        description="Number of graph nodes; overrides node_spacing when set.")
    coarse_levels: int = Field(
        0, ge=0, le=4,
        description="Coarser graphs solved first (each doubling the node spacing), so large motions of whole "
                    "parts are found before the details.")
    per_point: Literal["off", "refine", "only"] = Field(
        "off",
        description="One graph node per source vertex: 'off'; 'refine' (after the graph levels, one more level "
                    "with a node per vertex runs the softest stage); 'only' (the per-vertex graph is the only "
                    "level, for small meshes).")
    per_point_max_points: int = Field(
        20000, ge=100, le=1_000_000,
        description="per_point is refused for a source with more points than this (its system has 6 or 12 "
                    "unknowns per point).")
    blend_neighbors: int = Field(
        4, ge=1, le=16, description="Nodes blended onto each point (k nearest on the graph).")

    # --- matching and rejection ------------------------------------------------
    normal_neighbors: int = Field(
        12, ge=3, le=64, description="k of the k-nearest-neighbour plane fits for point-cloud normals.")
    point_to_plane_weight: float = Field(
        1.0, ge=0.0, le=1e6, description="Weight of the point-to-plane data term.")
    point_to_point_weight: float = Field(
        0.1, ge=0.0, le=1e6, description="Weight of the point-to-point data term.")
    symmetric_weight: float = Field(
        0.5, ge=0.0, le=1e6,
        description="Weight of the symmetric term (target points matched back to the deformed source); 0 turns it off.")
    surface_projection: bool = Field(
        False, description="For mesh targets, match to the closest point on the triangles, not only to the nearest "
                           "vertex (point-to-plane already follows the surface; measured less accurate by default).")
    max_distance: float = Field(
        0.15, gt=0.0, le=10.0,
        description="Reject matches farther than this (fraction of the diagonal).")
    max_distance_median_factor: float = Field(
        4.0, gt=0.0, le=1000.0,
        description="Reject matches farther than this multiple of the median match distance "
                    "(never below 3 mean edge lengths).")
    max_normal_angle: float = Field(
        60.0, gt=0.0, le=180.0, description="Reject matches whose normals differ by more than this angle, in degrees.")
    reject_boundary: bool = Field(True, description="Reject matches that land on the target's boundary.")
    reject_many_to_one: bool = Field(
        True, description="Reject matches whose target point maps back to a distant part of the source.")
    max_data_points: int = Field(
        30000, ge=100, le=10_000_000,
        description="Source points used in the data term during the solve (a deterministic subsample); "
                    "the result covers every point.")
    max_target_points: int = Field(
        300_000, ge=1000, le=50_000_000,
        description="A larger target is thinned to this many points (a fixed random subset) before matching.")

    # --- robust data term ------------------------------------------------------
    robust_kernel: Literal["none", "welsch", "geman_mcclure"] = Field(
        "none",
        description="Robust kernel on the data term, by iteratively reweighted least squares: 'none' (least "
                    "squares after the hard rejections), 'welsch' (w = exp(-d^2/2s^2)) or 'geman_mcclure' "
                    "(w = 1/(1 + d^2/s^2)^2); the scale s is annealed from wide to narrow over the stages.")
    robust_scale_start: float = Field(
        3.0, gt=0.0, le=1000.0,
        description="Robust kernel scale in the first stage, in node spacings.")
    robust_scale_end: float = Field(
        0.5, gt=0.0, le=1000.0,
        description="Robust kernel scale in the last stage, in node spacings (never below 2 sample spacings).")

    # --- deformation model -----------------------------------------------------
    regularizer: Literal["arap", "elastic", "tps"] = Field(
        "arap",
        description="Deformation model: 'arap' (rotation nodes, as rigid as possible; 6 unknowns per node), "
                    "'elastic' (affine nodes with neighbour consistency and the orthogonality energy "
                    "|A^T A - I|^2, so stretch costs elastic_rigidity times what ARAP charges; 12 unknowns per "
                    "node) or 'tps' (affine nodes, graph Laplacian of the displacements: stretch is free, "
                    "bending costs).")
    elastic_rigidity_start: float = Field(
        0.01, gt=0.0, le=1e4,
        description="For regularizer='elastic': weight of the orthogonality energy relative to the stiffness in "
                    "the first stage (about 1 charges stretch like ARAP; 0.1 keeps large poses with landmarks "
                    "from stretching onto the wrong part, at some cost on strongly stretching shapes).")
    elastic_rigidity: float = Field(
        0.01, gt=0.0, le=1e4,
        description="For regularizer='elastic': the same weight in the last stage (smaller lets the shape "
                    "stretch); geometric in between.")
    arap_robust_strain: float | None = Field(
        0.3, gt=0.0, le=100.0,
        description="For regularizer='arap': robust ARAP. In the stages with stiffness at most 1, the graph edges "
                    "are reweighted by a Cauchy kernel on their mismatch (IRLS, at every Gauss-Newton step), "
                    "with this strain times the node spacing as the scale: edges that must bend or stretch much "
                    "more than this count less, so the deformation concentrates at joints instead of spreading "
                    "over (and sliding along) whole limbs. None: plain least squares (better on a strong uneven "
                    "stretch, like the elastic cow's frames 2 to 8; regularizer='elastic' is better still there).")
    stretch_refinement: bool = Field(
        True,
        description="For regularizer='arap': after the solve (and global matching), run its softest stretch_stages "
                    "stiffness stages again with the elastic model (affine nodes) from its result, and keep that "
                    "refinement when it explains the target clearly better (the global matching's coverage score, "
                    "beyond the target's noise, below 0.8x the ARAP result's): a shape that stretches is fitted "
                    "without choosing the model beforehand, a pose ARAP fits stays ARAP's. With colors, a kept "
                    "refinement runs once more from its result (kept when it covers the target no worse), and one "
                    "that is not kept runs once more on the geometry alone (colors far from the truth can hold a "
                    "stretch back). The refinement costs about a third to a half of the solve's time, also when it "
                    "is not kept; false turns it off. result.stretch reports what was decided.")
    stretch_stages: int = Field(
        4, ge=1, le=50,
        description="Stiffness stages of the stretch refinement: the last this many of the finest graph's schedule "
                    "(1 to 50; at most stiffness_stages; a per-vertex refinement level runs its one stage).")
    stretch_rigidity: float = Field(
        0.03, gt=0.0, le=1e4,
        description="The elastic rigidity (as elastic_rigidity) of the stretch refinement: stretch costs about this "
                    "fraction of what ARAP charges (1 charges it the same, smaller lets the shape stretch more).")

    # --- stiffness schedule and landmarks --------------------------------------
    stiffness_start: float = Field(
        10.0, gt=0.0, le=1e8, description="Regularizer weight in the first (stiffest) stage.")
    stiffness_end: float = Field(
        0.1, gt=0.0, le=1e8, description="Regularizer weight in the last (softest) stage.")
    stiffness_stages: int = Field(
        5, ge=1, le=50, description="Stages from stiff to soft, spaced geometrically.")
    landmark_weight: float = Field(
        10.0, ge=0.0, le=1e8, description="Weight of the landmark term, relative to the data term.")
    landmark_decay: bool = Field(
        True, description="Halve the landmark weight after each stage (landmarks guide, the data decides).")

    # --- colors (photometric term) ----------------------------------------------
    color_weight: float | None = Field(
        None, ge=0.0, le=1e4,
        description="Weight of the photometric term (colored ICP: the source's color against the target's color "
                    "field at the deformed point, on its tangent plane), used only when both inputs carry colors. "
                    "1 holds a pair along a typical color gradient as firmly as the point-to-plane term holds it "
                    "along the normal; 0 turns it off; None: 1, the measured default (0 to 10000; bench/COLOR.md).")
    color_mode: Literal["luminance", "rgb"] = Field(
        "luminance",
        description="Color channels compared: 'luminance' (one residual per pair) or 'rgb' (luma and two "
                    "opponent channels, three residuals per pair).")
    color_max_stiffness: float = Field(
        0.4, gt=0.0, le=1e8,
        description="The photometric term joins in the stiffness stages with a stiffness at most this (the "
                    "schedule's softer stages): a color residual only points the right way within about a texture "
                    "feature of the truth, so the stiff stages find the large motion from the geometry alone "
                    "(0.4: the last two of the default five stages; bench/COLOR.md).")
    color_normalize: bool = Field(
        True,
        description="Remove a global gain and offset between the two inputs' colors (per channel, per stiffness "
                    "stage, from the median and spread of the matched pairs' colors).")
    color_kernel_scale: float | None = Field(
        0.1, gt=0.0, le=10.0,
        description="Welsch kernel scale on the color residual, in color units (colors run from 0 to 1): pairs "
                    "whose colors disagree by much more count less (color noise, shadows, specular spots); None: "
                    "least squares.")
    color_match_scale: float | None = Field(
        None, gt=0.0, le=10.0,
        description="When set, the geometric data term's matches are also down-weighted by a Welsch kernel of this "
                    "scale (color units) on their color disagreement; None: colors do not affect the matching.")

    # --- global matching -------------------------------------------------------
    global_matching: bool = Field(
        True,
        description="After the registration, compare it with pose-invariant matches (geodesic distances to "
                    "reliably matched anchor points); when a part locked onto the wrong target part (a limb "
                    "that swung past another) or stayed a few percent off where the matches are precise, register "
                    "again guided by those matches and keep whichever "
                    "covers the target clearly better. The check is cheap (a fraction of a second on 10k "
                    "vertices); a guided solve doubles the time. Skipped after a settled rigid fit (every source "
                    "point already on the target) when no colors are used. Sequences run it for the "
                    "template-to-first-frame registration.")
    guided_polish_stages: int = Field(
        2, ge=0, le=20,
        description="After a guided solve (global_matching), run this many of the softest stiffness stages again "
                    "from its result without the guides (0 to 20; 0 keeps the guided result as it is): the "
                    "geodesic guides fix which target part a limb belongs to but are each about 2 % of the "
                    "diagonal off, and pull the end result.")
    color_guides: bool = Field(
        True,
        description="When colors are used (color_weight) and the global matching runs a guided solve, first move "
                    "each of its geodesic matches, within 5 % of the diagonal, onto the target point whose colors "
                    "around it look most like its source point's (a rotation-invariant descriptor of the luminance "
                    "at four scales; a flat color moves nothing). The geodesic matches are 1-2 % of the diagonal "
                    "off; on textured inputs the moved ones are mostly exact. No effect without colors.")

    # --- optimizer -------------------------------------------------------------
    max_iterations: int = Field(15, ge=1, le=1000, description="Gauss-Newton steps per stage, at most.")
    tolerance: float = Field(
        1e-3, gt=0.0, lt=1.0, description="A stage ends when the relative energy change falls below this.")
    motion_tolerance: float = Field(
        1e-3, gt=0.0, lt=1.0,
        description="A stage also ends when no graph node moves farther than this in a step (fraction of the "
                    "diagonal).")

    @model_validator(mode="after")
    def _check_schedule(self) -> RegistrationParams:
        if self.stiffness_end > self.stiffness_start:
            raise ValueError("stiffness_end must not exceed stiffness_start (the schedule goes from stiff to soft)")
        if self.elastic_rigidity > self.elastic_rigidity_start:
            raise ValueError("elastic_rigidity must not exceed elastic_rigidity_start (rigid to stretchy)")
        if self.robust_scale_end > self.robust_scale_start:
            raise ValueError("robust_scale_end must not exceed robust_scale_start (the scale goes from wide to narrow)")
        if self.point_to_plane_weight == 0 and self.point_to_point_weight == 0:
            raise ValueError("point_to_plane_weight and point_to_point_weight cannot both be 0")
        return self

    @classmethod
    def fast(cls, **overrides) -> RegistrationParams:
        """A quicker setting: three stages of at most five steps on 2000 data points, a coarser
        graph, no symmetric term, no orientation search (inputs given roughly aligned, or with
        landmarks: the search costs about 0.5 s, as much as the rest of a fast solve), 15 rigid ICP
        steps and no stretch refinement (it refined fast()'s whole three-stage schedule again with
        affine nodes, 38 % of its time; shapes that stretch then end 3-6x the defaults' error, cow
        5->8 0.96 % against 0.36, cow 1->3 0.31 against 0.07). The global matching stays: without it
        (and without the stretch refinement) the gallop's limbs stay on the wrong legs, 4.4 %, worse
        than trimesh's nricp_amberg. On the benchmark's 18 real pairs it runs about 5x faster than
        the defaults and 28x faster than amberg (bench/PROFILE.md, method `ours-fast`)."""
        return cls(**{**FAST_SETTINGS, **overrides})

    def stiffness_schedule(self) -> list[float]:
        """Regularizer weights per stage, geometric from stiffness_start to stiffness_end."""
        return geometric(self.stiffness_start, self.stiffness_end, self.stiffness_stages)

    def rigidity_schedule(self) -> list[float]:
        """Elastic rigidity κ per stage, geometric from elastic_rigidity_start to elastic_rigidity."""
        return geometric(self.elastic_rigidity_start, self.elastic_rigidity, self.stiffness_stages)

    def colors_at(self, stiffness: float) -> bool:
        """Whether the photometric term joins a fit at this regularizer stiffness (color_max_stiffness, with a
        relative slack for a schedule's rounding)."""
        return stiffness <= self.color_max_stiffness * (1 + 1e-9)


def geometric(start: float, end: float, n: int) -> list[float]:
    """n values from start to end in a geometric progression (just end when n is 1)."""
    if n == 1:
        return [end]
    ratio = (end / start) ** (1.0 / (n - 1))
    return [start * ratio**i for i in range(n)]


FAST_SETTINGS = {
    "stiffness_stages": 3,
    "max_iterations": 5,
    "max_data_points": 2000,
    "symmetric_weight": 0.0,
    "node_spacing": 0.04,
    "guided_polish_stages": 1,
    "rigid_orientation_search": False,
    "stretch_refinement": False,
    "rigid_iterations": 15,
}
"""The fields RegistrationParams.fast() changes from the defaults."""
