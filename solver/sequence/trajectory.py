"""Energies over a whole sequence: per-frame terms stacked in time, and the trajectory terms.

The unknowns of a sequence are frame-major: frame t's node increments x_t = (ω_j, δt_j)_j occupy
columns 6M t .. 6M (t+1) - 1 (node-major inside a frame, as in solver.deformation).

Trajectory terms act on the node positions x_j(t) = g_j + t_j(t). The rest positions g_j are the
same in every frame, so differences in time only see the translations:

    acceleration:  r_acc(j, t) = √(α/M) (t_j(t+1) - 2 t_j(t) + t_j(t-1)),   t = 1 .. T-2
    velocity:      r_vel(j, t) = √(β/M) (t_j(t+1) - t_j(t)),                t = 0 .. T-2

(α = acceleration_weight, β = velocity_weight; dividing by M makes each frame's share a mean
over nodes, like the data term's mean over points). Both are linear in δt with constant
Jacobians, J_acc = √(α/M) (D₂ ⊗ S) and J_vel = √(β/M) (D₁ ⊗ S), D₂ / D₁ the second / first
difference matrices in time and S (3M, 6M) the selection of the translation columns. The
normal equations are block-banded in time: block (t, s) is nonzero only for |t - s| ≤ 2.

The causal prior used while tracking frame t with frames t-1 and t-2 fixed is the same energy
restricted to frame t: r = √(w/M) (t_j(t) - c_j), with c = 2 t(t-1) - t(t-2) for the
acceleration and c = t(t-1) for the velocity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from ..deformation import DOF, NodeTransforms
from ..energies import normal_equations_all
from .parallel import map_frames


@dataclass
class SequenceTransforms:
    """The node transforms of every frame, all on one graph (same nodes)."""

    frames: list[NodeTransforms]

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def num_nodes(self) -> int:
        return len(self.frames[0].nodes)

    def translations(self) -> np.ndarray:
        """(T, M, 3)."""
        return np.stack([f.translations for f in self.frames])

    def positions(self) -> np.ndarray:
        """(T, M, 3) node positions g_j + t_j(t)."""
        return np.stack([f.nodes + f.translations for f in self.frames])

    def trajectory_term(self, acceleration_weight: float, velocity_weight: float, spacing: float) -> TrajectoryTerm:
        """The acceleration and velocity terms on these transforms' unknowns (the translations; `spacing`, the
        graph's, scales what an affine subclass's matrices count)."""
        return TrajectoryTerm(self.num_frames, self.num_nodes, acceleration_weight, velocity_weight)

    def updated(self, step: np.ndarray) -> SequenceTransforms:
        """Apply a frame-major step (T * 6M,)."""
        size = DOF * self.num_nodes
        return SequenceTransforms([f.updated(step[t * size:(t + 1) * size]) for t, f in enumerate(self.frames)])


def translation_selection(num_nodes: int) -> sparse.csr_matrix:
    """S (3M, 6M): row 3j + d picks column 6j + 3 + d (node j's δt_d)."""
    rows = np.arange(3 * num_nodes)
    cols = DOF * (rows // 3) + 3 + rows % 3
    return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * num_nodes, DOF * num_nodes))


def difference_matrix(num_frames: int, order: int) -> sparse.csr_matrix:
    """(T - order, T) first (1 -1) or second (1 -2 1) differences along time."""
    rows = max(num_frames - order, 0)
    stencil = [-1.0, 1.0] if order == 1 else [1.0, -2.0, 1.0]
    diags = [np.full(rows, c) for c in stencil]
    return sparse.diags(diags, list(range(order + 1)), shape=(rows, num_frames), format="csr")


class TrajectoryTerm:
    """Acceleration (weight α) and velocity (weight β) on the node trajectories of all frames.

    selection S (W, D): the rows of one frame's D unknowns the terms act on, scaled (default: the translations of
    rotation nodes, translation_selection); J_acc = √(α/M) (D₂ ⊗ S), J_vel = √(β/M) (D₁ ⊗ S), applied to the frames'
    transforms laid out like the unknowns (_stacked)."""

    def __init__(self, num_frames: int, num_nodes: int, acceleration_weight: float, velocity_weight: float,
                 selection: sparse.csr_matrix | None = None):
        self.num_frames = num_frames
        self.num_nodes = num_nodes
        sel = translation_selection(num_nodes) if selection is None else selection
        self._width = sel.shape[0]
        blocks = []
        self._orders = []
        if acceleration_weight > 0 and num_frames >= 3:
            blocks.append(np.sqrt(acceleration_weight / num_nodes) * sparse.kron(difference_matrix(num_frames, 2), sel))
            self._orders.append(2)
        if velocity_weight > 0 and num_frames >= 2:
            blocks.append(np.sqrt(velocity_weight / num_nodes) * sparse.kron(difference_matrix(num_frames, 1), sel))
            self._orders.append(1)
        n = sel.shape[1] * num_frames
        self.jacobian = sparse.vstack(blocks).tocsr() if blocks else sparse.csr_matrix((0, n))
        self.hessian = (self.jacobian.T @ self.jacobian).tocsr()
        # the residual is J applied to the stacked translations laid out like the unknowns
        self._layout_rows = DOF * np.arange(num_frames * num_nodes)[:, None] + 3 + np.arange(3)

    def _stacked(self, transforms: SequenceTransforms) -> np.ndarray:
        x = np.zeros(DOF * self.num_nodes * self.num_frames)
        x[self._layout_rows.ravel()] = transforms.translations().reshape(-1)
        return x

    def residuals(self, transforms: SequenceTransforms) -> np.ndarray:
        return self.jacobian @ self._stacked(transforms)

    def linearize(self, transforms: SequenceTransforms):
        return self.residuals(transforms), self.jacobian

    def normal_equations(self, transforms: SequenceTransforms):
        x = self._stacked(transforms)
        r = self.jacobian @ x
        return self.hessian, self.hessian @ x, float(r @ r)

    def per_frame_energy(self, transforms: SequenceTransforms) -> np.ndarray:
        """(T,) each frame's share: every residual split evenly over the frames its stencil touches."""
        share = np.zeros(self.num_frames)
        r = self.residuals(transforms)
        offset = 0
        for order in self._orders:                  # T - order rows of `_width` residuals per term
            rows = self.num_frames - order
            e = (r[offset:offset + rows * self._width].reshape(rows, self._width) ** 2).sum(axis=1)
            for k in range(order + 1):
                share[k:k + rows] += e / (order + 1)
            offset += rows * self._width
        return share


class TranslationPriorTerm:
    """r = √(w/M) (t_j - c_j) on one frame's translations: the causal trajectory terms while tracking."""

    def __init__(self, centers: np.ndarray, weight: float):
        self.centers = centers
        self.num_nodes = len(centers)
        self.scale = np.sqrt(weight / self.num_nodes)
        self.jacobian = self.scale * translation_selection(self.num_nodes)
        self.hessian = (self.jacobian.T @ self.jacobian).tocsr()

    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        return (self.scale * (transforms.translations - self.centers)).ravel()

    def linearize(self, transforms: NodeTransforms):
        return self.residuals(transforms), self.jacobian

    def normal_equations(self, transforms: NodeTransforms):
        r = self.residuals(transforms)
        return self.hessian, self.jacobian.T @ r, float(r @ r)


class FramesTerm:
    """Per-frame terms (each a list of terms on that frame's NodeTransforms), stacked block-diagonally."""

    def __init__(self, frame_terms: list[list]):
        self.frame_terms = frame_terms

    def residuals(self, transforms: SequenceTransforms) -> np.ndarray:
        per_frame = map_frames(lambda terms, f: np.concatenate([term.residuals(f) for term in terms]),
                               self.frame_terms, transforms.frames)
        return np.concatenate(per_frame)

    def linearize(self, transforms: SequenceTransforms):
        rs, js = [], []
        for terms, f in zip(self.frame_terms, transforms.frames):
            parts = [term.linearize(f) for term in terms]
            rs.append(np.concatenate([p[0] for p in parts]))
            js.append(sparse.vstack([p[1] for p in parts]))
        return np.concatenate(rs), sparse.block_diag(js, format="csr")

    def normal_equations(self, transforms: SequenceTransforms):
        per_frame = map_frames(normal_equations_all, self.frame_terms, transforms.frames)
        return (block_diagonal([h for h, _, _ in per_frame]),
                np.concatenate([g for _, g, _ in per_frame]), sum(e for _, _, e in per_frame))

    def per_frame_energy(self, transforms: SequenceTransforms) -> list[list[float]]:
        """[t][k] r·r of frame t's k-th term."""
        out = []
        for terms, f in zip(self.frame_terms, transforms.frames):
            out.append([float(np.dot(r, r)) for r in (term.residuals(f) for term in terms)])
        return out


def block_diagonal(blocks: list) -> sparse.csr_matrix:
    """scipy.sparse.block_diag(blocks, format="csr") for square sparse blocks (n_t, n_t), built by stacking
    their CSR arrays with offsets (measured: ~90 ms -> a few ms for 16 frames of 1908 unknowns)."""
    csr = [sparse.csr_matrix(b) for b in blocks]
    offsets = np.concatenate([[0], np.cumsum([b.shape[0] for b in csr])])
    nnz = np.concatenate([[0], np.cumsum([b.nnz for b in csr])])
    index = np.int32 if max(offsets[-1], nnz[-1]) < np.iinfo(np.int32).max else np.int64
    indptr = np.empty(offsets[-1] + 1, dtype=index)
    indices = np.empty(nnz[-1], dtype=index)
    indptr[0] = 0
    for t, b in enumerate(csr):
        np.add(b.indptr[1:], nnz[t], out=indptr[offsets[t] + 1:offsets[t + 1] + 1], casting="unsafe")
        np.add(b.indices, offsets[t], out=indices[nnz[t]:nnz[t + 1]], casting="unsafe")
    data = np.concatenate([b.data for b in csr])
    n = int(offsets[-1])
    out = sparse.csr_matrix((data, indices, indptr), shape=(n, n))
    out.has_sorted_indices = all(b.has_sorted_indices for b in csr)
    return out
