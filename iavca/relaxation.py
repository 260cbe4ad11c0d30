"""As-rigid-as-possible relaxation of the soft tissue's interior after the repair.

Skinning blends the bones' transforms node by node; where a joint flexes far (the hip and knee
in sitting and squatting) the tissue between skin and bones ends up squeezed along one
direction while it has room in another, and node moves one at a time (the smoothing pass)
cannot even that out. This pass moves the interior soft-tissue nodes together so that each
element is as close as it can be to a rotated copy of its rest shape: the
as-rigid-as-possible energy of Sorkine and Alexa ("As-rigid-as-possible surface modeling",
SGP 2007) on linear tetrahedra (as in Chao et al., "A simple geometric model for elastic
deformations", SIGGRAPH 2010):

    E(x) = sum_t V_t || F_t(x) - R_t ||_F^2,   F_t = sum_a x_a grad(phi_a)^T,

alternating the best rotation R_t of each element (the polar factor of F_t, by Higham's
scaled Newton iteration, :func:`nearest_rotations`) and the positions of the free nodes for
those rotations (one sparse linear solve with the rest mesh's stiffness matrix, factored once
per avatar). The nodes that are not free stay where they are: the pipeline frees the soft
tissue off the tissue interfaces (organ surfaces) and the skin of the transition regions
(:meth:`iavca.pipeline.Repositioner.relaxation_free`). Tissue that moved rigidly with a
segment is already at the energy's minimum; the transition regions relax, and the tissue next
to them may give way too. The energy does not keep elements from inverting, nor tissue out of
the bones of other segments (there is no contact): the pipeline repairs what it inverts, holds
what it pushes into bone and keeps the result only if it is better
(:meth:`iavca.pipeline.Repositioner._relax`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from . import kernels
from .model import FEModel
from .weights import assemble_stiffness, barycentric_gradients

log = logging.getLogger(__name__)

#: Rotation / position alternations per pose (measured on the standard female_small and
#: male_average sitting, transition regions only: 10 took the finished pose from 1.08 / 1.71 %
#: of elements below scaled Jacobian 0.2 to 1.00 / 1.53 %; 25 gained another 0.01 point).
ITERATIONS = 10
#: Newton steps of the polar decomposition (:func:`nearest_rotations`): with Higham's scaling
#: they reach rounding for condition numbers far beyond a skinned element's.
POLAR_ITERATIONS = 6


@dataclass(frozen=True, eq=False)
class InteriorRelaxer:
    """The relaxation fitted to one mesh and one set of free nodes (see the module docstring).

    ``tets`` (E, 4) the elements with a free node, ``grads`` (E, 4, 3) their rest barycentric
    gradients (1/mm), ``volumes`` (E,) their rest volumes (mm^3), ``free`` (F,) / ``fixed`` (C,)
    node indices; ``factor`` the factored free-free block of the stiffness matrix, ``coupling``
    its free-fixed block (F, C), ``scatter`` (N, 4E) adds each element corner's term to its node.
    """

    tets: np.ndarray
    grads: np.ndarray
    volumes: np.ndarray
    free: np.ndarray
    fixed: np.ndarray
    factor: object
    coupling: sp.csr_matrix
    scatter: sp.csr_matrix

    @classmethod
    def fit(cls, model: FEModel, free: np.ndarray) -> InteriorRelaxer:
        """Fit to ``model``'s rest mesh; ``free`` (N,) bool marks the nodes that may move."""
        free = np.asarray(free, bool)
        elements = np.flatnonzero(free[model.tets].any(axis=1))
        tets = model.tets[elements]
        grads, volumes = barycentric_gradients(model.nodes_mm, tets)
        stiffness = assemble_stiffness(tets, grads, volumes, model.n_nodes)
        moving, staying = np.flatnonzero(free), np.flatnonzero(~free)
        rows = stiffness[moving]
        factor = splu(rows[:, moving].tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        scatter = sp.csr_matrix((np.ones(tets.size), (tets.ravel(), np.arange(tets.size))), shape=(model.n_nodes, tets.size))
        log.debug("interior relaxation: %d free nodes, %d elements", moving.size, len(tets))
        return cls(tets, grads, volumes, moving, staying, factor, rows[:, staying].tocsr(), scatter)

    def relax(self, nodes_mm: np.ndarray, iterations: int = ITERATIONS) -> np.ndarray:
        """(N, 3) ``nodes_mm`` with the free nodes moved to lower the as-rigid-as-possible
        energy, ``iterations`` alternations; fixed nodes are returned exactly as given."""
        x = np.array(nodes_mm, float)
        if not self.free.size:
            return x
        held = self.coupling @ x[self.fixed]
        corner = np.empty(self.grads.shape)
        for _ in range(iterations):
            kernels.arap_corner_terms(x, self.tets, self.grads, self.volumes, POLAR_ITERATIONS, corner)
            rhs = self.scatter @ corner.reshape(-1, 3)
            x[self.free] = self.factor.solve(rhs[self.free] - held)
        return x


def nearest_rotations(f: np.ndarray) -> np.ndarray:
    """(E, 3, 3) the rotation nearest to each matrix of ``f`` (E, 3, 3) in the Frobenius norm, as
    the relaxation computes it (:func:`iavca.kernels.nearest_rotations`: Higham's scaled Newton
    iteration for the polar factor; SVD for inverted or flat matrices)."""
    f = np.ascontiguousarray(f, dtype=np.float64)
    out = np.empty_like(f)
    kernels.nearest_rotations(f, POLAR_ITERATIONS, out)
    return out
