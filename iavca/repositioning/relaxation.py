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
(:meth:`iavca.repositioning.pipeline.Repositioner.relaxation_free`). Tissue that moved rigidly with a
segment is already at the energy's minimum; the transition regions relax, and the tissue next
to them may give way too. The energy does not keep elements from inverting, nor tissue out of
the bones: the pipeline repairs what it inverts and keeps the result only if it is better
(:meth:`iavca.repositioning.pipeline.Repositioner._relax`).

Contact with the bones (:mod:`iavca.mesh.contact`): given the posed bones as obstacles, a free node
that an alternation puts inside a bone becomes a contact, kept from then on on the outer side
of the bone's tangent plane near it (sliding along it, the plane refreshed at each
alternation): each position solve becomes

    min_x  x^T K x / 2 - b^T x   subject to   n_c . x_(i_c) >= d_c  for each contact c,

solved with the factor of ``K`` already at hand: ``Z = K^-1 E`` (``E`` the unit columns of the
contact nodes; only its rows at the contact nodes are needed, the block of ``K^-1`` there,
:class:`iavca.mesh.factor.InverseBlock`), the unconstrained solution ``y``; for the contacts
held on their planes (:meth:`_Contacts._constrained` finds which) the multipliers of the small
system ``(Z_(i_c, i_c') n_c . n_c') lambda = n_c . y_(i_c) - d_c`` and ``x = y - K^-1 sum_c
e_(i_c) lambda_c n_c^T`` (one solve). A solve that still leaves nodes inside a bone takes them in and is
done again, ``CONTACT_ROUNDS`` times at most per alternation, and the alternations go on
(``CONTACT_EXTRA_ITERATIONS`` at most) while new contacts appear.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from ..anatomy.weights import assemble_stiffness, barycentric_gradients
from ..mesh import kernels
from ..mesh.contact import ContactObstacles
from ..mesh.factor import Factor, InverseBlock, spd_factor
from ..mesh.model import FEModel

log = logging.getLogger(__name__)

#: Rotation / position alternations per pose: more gained under 0.01 point of elements below
#: scaled Jacobian 0.2 in the sittings measured.
ITERATIONS = 10
#: Newton steps of the polar decomposition (:func:`nearest_rotations`): with Higham's scaling
#: they reach rounding for condition numbers far beyond a skinned element's.
POLAR_ITERATIONS = 6
#: Position solves per alternation at most while they leave nodes inside a bone (with contact).
CONTACT_ROUNDS = 4
#: Alternations beyond ``iterations`` while new contacts appear (a deep squat's contacts keep
#: appearing for ten alternations or so).
CONTACT_EXTRA_ITERATIONS = 5
#: At most this many contacts unless told (the block of ``K^-1`` they keep is C x C); nodes
#: beyond are left to the pipeline's check.
MAX_CONTACTS = 1000
#: Rounds of the primal-dual active set deciding which contacts a solve holds on their planes.
ACTIVE_SET_ROUNDS = 10


@dataclass(frozen=True, eq=False)
class InteriorRelaxer:
    """The relaxation fitted to one mesh and one set of free nodes (see the module docstring).

    ``tets`` (E, 4) the elements with a free node, ``grads`` (E, 4, 3) their rest barycentric
    gradients (1/mm), ``volumes`` (E,) their rest volumes (mm^3), ``free`` (F,) / ``fixed`` (C,)
    node indices; ``factor`` the factored free-free block of the stiffness matrix
    (:func:`iavca.mesh.factor.spd_factor`), ``coupling``
    its free-fixed block (F, C), ``scatter`` (N, 4E) adds each element corner's term to its node.
    """

    tets: np.ndarray
    grads: np.ndarray
    volumes: np.ndarray
    free: np.ndarray
    fixed: np.ndarray
    factor: Factor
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
        factor = spd_factor(rows[:, moving])
        scatter = sp.csr_matrix(
            (np.ones(tets.size), (tets.ravel(), np.arange(tets.size))), shape=(model.n_nodes, tets.size)
        )
        log.debug("interior relaxation: %d free nodes, %d elements", moving.size, len(tets))
        return cls(tets, grads, volumes, moving, staying, factor, rows[:, staying].tocsr(), scatter)

    def relax(
        self,
        nodes_mm: np.ndarray,
        iterations: int = ITERATIONS,
        obstacles: ContactObstacles | None = None,
        max_contacts: int = MAX_CONTACTS,
    ) -> np.ndarray:
        """(N, 3) ``nodes_mm`` with the free nodes moved to lower the as-rigid-as-possible
        energy, ``iterations`` alternations; fixed nodes are returned exactly as given. With
        ``obstacles`` (the posed bones, :mod:`iavca.mesh.contact`, or the skin for itself,
        :mod:`iavca.mesh.selfcontact`) no free node ends inside one that was not there at the
        start (within ``max_contacts``, whose C x C block of ``K^-1`` it keeps; see the module
        docstring)."""
        x = np.array(nodes_mm, float)
        if not self.free.size:
            return x
        held = self.coupling @ x[self.fixed]
        corner = np.empty(self.grads.shape)
        contacts = _Contacts(self, obstacles, x, max_contacts) if obstacles is not None else None
        k = -1
        for k in range(iterations + (CONTACT_EXTRA_ITERATIONS if contacts is not None else 0)):
            kernels.arap_corner_terms(x, self.tets, self.grads, self.volumes, POLAR_ITERATIONS, corner)
            rhs = self.scatter @ corner.reshape(-1, 3)
            unconstrained = self.factor.solve(rhs[self.free] - held)
            if contacts is None:
                x[self.free] = unconstrained
                continue
            added = contacts.solve(x, unconstrained)
            if k >= iterations - 1 and not added:
                break
        if contacts is not None:
            log.info("interior relaxation: %d contacts, %d alternations", contacts.nodes.size, k + 1)
        return x


class _Contacts:
    """The growing active set of one contact relaxation (:meth:`InteriorRelaxer.relax`):
    ``nodes`` (C,) the nodes in contact, ``inverse`` the block of ``K^-1`` at their rows
    (:class:`iavca.mesh.factor.InverseBlock`)."""

    def __init__(self, relaxer: InteriorRelaxer, obstacles: ContactObstacles, start_mm: np.ndarray, max_contacts: int):
        self.relaxer, self.obstacles, self.max_contacts = relaxer, obstacles, max_contacts
        self.position = np.full(len(start_mm), -1, np.int64)  # node -> row among the free nodes
        self.position[relaxer.free] = np.arange(relaxer.free.size)
        self.nodes = np.zeros(0, np.int64)
        self.inverse = InverseBlock(relaxer.factor)

    def solve(self, x: np.ndarray, unconstrained: np.ndarray) -> int:
        """Set the free nodes of ``x`` (N, 3; in place) to the position solve's solution
        ``unconstrained`` (F, 3) corrected for the contacts, taking in the nodes it leaves
        inside a bone and solving again (``CONTACT_ROUNDS``). Returns how many contacts it added."""
        added = 0
        normals, offsets = self.obstacles.planes(x, self.nodes)
        for round_ in range(CONTACT_ROUNDS + 1):
            x[self.relaxer.free] = self._constrained(unconstrained, normals, offsets)
            if round_ == CONTACT_ROUNDS:
                break
            inside = self.obstacles.inside(x)
            inside = inside[self.position[inside] >= 0]
            new = np.setdiff1d(inside, self.nodes)[: max(self.max_contacts - self.nodes.size, 0)]
            if not inside.size or (not new.size and self.nodes.size >= self.max_contacts):
                break
            if new.size:
                self.inverse.add(self.position[new])
                self.nodes = np.concatenate([self.nodes, new])
                added += new.size
            normals, offsets = self.obstacles.planes(x, self.nodes)
        return added

    def _constrained(self, unconstrained: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(F, 3) the position solve's solution with no contact node on the inner side of its
        plane: the contacts held on their planes are found by a primal-dual active set
        (Hintermueller, Ito, Kunisch, SIAM J. Optim. 13(3), 2003) on the contact nodes alone
        (``Z_(i_c, i_c')``: the block of ``K^-1``): first those the unconstrained solution
        leaves inside, then, until nothing changes (``ACTIVE_SET_ROUNDS`` at most), those whose
        multiplier pulls them towards the bone are let go and those left inside are held; the
        held contacts' forces then move every free node (one solve)."""
        if not self.nodes.size:
            return unconstrained
        rows, block = self.inverse.rows, self.inverse.block  # the contact nodes among the free ones
        gram = normals @ normals.T
        gap = np.einsum("ij,ij->i", normals, unconstrained[rows]) - offsets  # < 0: on the inner side
        held = gap < 0.0
        forces = np.zeros_like(normals)
        for _ in range(ACTIVE_SET_ROUNDS):
            if not held.any():
                return unconstrained
            h = np.flatnonzero(held)
            multipliers = _contact_solve(block[np.ix_(h, h)] * gram[np.ix_(h, h)], gap[h])
            forces = np.zeros_like(normals)
            forces[h] = multipliers[:, None] * normals[h]
            at_contacts = unconstrained[rows] - block @ forces
            now = held.copy()
            now[h[multipliers > 0.0]] = False  # the force on a node is -multiplier * normal: > 0 pulls it in
            free = np.flatnonzero(~held)
            now[free[np.einsum("ij,ij->i", normals[free], at_contacts[free]) < offsets[free]]] = True
            if np.array_equal(now, held):
                break
            held = now
        pushes = np.zeros_like(unconstrained)
        pushes[rows] = forces
        return unconstrained - self.relaxer.factor.solve(pushes)


def _contact_solve(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``matrix^-1 rhs`` for the held contacts' (H, H) system: ``K^-1``'s block (positive
    definite) times the normals' Gram matrix (positive semi-definite, unit diagonal), positive
    definite by Schur's product theorem. Beyond ``MAX_CONTACTS`` rows (a deep fold's thousands,
    with ``skin_contact_max_nodes`` raised) by Cholesky, 1.7 times faster than LU at 3,900; LU
    below, and where rounding leaves it not quite positive definite."""
    if len(rhs) > MAX_CONTACTS:
        try:
            return cho_solve(cho_factor(matrix, check_finite=False), rhs, check_finite=False)
        except LinAlgError:
            pass
    return np.linalg.solve(matrix, rhs)


def nearest_rotations(f: np.ndarray) -> np.ndarray:
    """(E, 3, 3) the rotation nearest to each matrix of ``f`` (E, 3, 3) in the Frobenius norm, as
    the relaxation computes it (:func:`iavca.mesh.kernels.nearest_rotations`: Higham's scaled Newton
    iteration for the polar factor; SVD for inverted or flat matrices)."""
    f = np.ascontiguousarray(f, dtype=np.float64)
    out = np.empty_like(f)
    kernels.nearest_rotations(f, POLAR_ITERATIONS, out)
    return out
