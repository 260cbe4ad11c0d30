"""Simultaneous untangling and smoothing of a local region of a deformed mesh (the quality
gate's main solver).

The free nodes within a few element rings of the inverted elements are moved together by
minimising, with L-BFGS-B, the summed distortion of every element they touch:

    eta(S) = |S|_F^2 / (3 h(sigma)^(2/3)),   sigma = det S,   h(sigma) = (sigma + sqrt(sigma^2 + 4 delta^2)) / 2

(Escobar, Rodriguez, Montenegro, Montero, Gonzalez-Yuste, "Simultaneous untangling and
smoothing of tetrahedral meshes", Comput. Methods Appl. Mech. Engrg. 192 (2003) 2775-2787).
``h`` replaces ``sigma`` so that the objective stays finite, smooth and decreasing towards
positive volume while an element is inverted; ``delta`` shrinks in stages as the region
untangles. ``S = A A0^-1`` maps each element's rest shape to its deformed shape (``A``, ``A0``:
its three edge vectors from corner 0, columns), so ``eta`` is 1 for an element that keeps its
rest shape up to rotation and scale, and the solver restores rest shapes rather than pushing
every element towards the regular tetrahedron.

Fixed nodes (bones, the skin) never move; every free node stays inside a box within the ball
of the caller's distance bound around its start (or around where an earlier pass started),
which L-BFGS-B enforces exactly.

With the posed bones as obstacles (:mod:`iavca.mesh.contact`), each free node within
``CONTACT_NEAR_EDGES`` of its mean edge length of a bone's surface is kept on the outer side of
the bone's tangent plane nearest to it (where it starts, if it starts on the inner side) by a
penalty added to the objective, ``CONTACT_WEIGHT * sum_i max(0, (d_i - n_i . x_i) / l_i)^2``
(``l_i`` its mean edge length): the repair untangles without pushing tissue into a bone.
Fixed planes (:class:`~iavca.mesh.contact.Planes`, the skin of a parted fold) join the same
penalty for the free nodes they name.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from .contact import Obstacles, Planes
from .model import FEModel
from .quality import scaled_jacobians
from .topology import present

log = logging.getLogger(__name__)

#: delta of h(sigma) at the first stage is sqrt(EPSILON (EPSILON - sigma_min)) (Escobar et
#: al.'s choice, sigma_min the most negative volume ratio of the region); it shrinks by
#: DELTA_SHRINK at each further stage.
EPSILON = 1e-3
DELTA_SHRINK = 0.1
#: Stages of shrinking delta, and L-BFGS-B iterations per stage, unless told.
STAGES = 4
ITERATIONS = 300
#: How often (iterations) the solver checks whether the region is untangled, to stop early.
CHECK_EVERY = 10
#: L-BFGS-B's memory (corrections kept), unless told: SciPy's default.
MEMORY = 10
#: With obstacles: the free nodes nearer a bone's surface than this many of their mean edge
#: lengths are kept out of it ...
CONTACT_NEAR_EDGES = 3.0
#: ... by a penalty of this weight per squared edge length of a node's depth past its plane
#: (an element's distortion is ~1 at its rest shape: a node 0.03 edge past its plane costs as
#: much as one element doubled in distortion).
CONTACT_WEIGHT = 1e3


@dataclass(frozen=True)
class UntangleResult:
    """Node positions (N, 3) mm after untangling, the scaled Jacobian of every element (M,)
    there, the region solved (free node and element counts) and its elements below the
    threshold before and after."""

    nodes_mm: np.ndarray
    scaled_jacobians: np.ndarray
    n_free: int
    n_elements: int
    inverted_before: int
    inverted_after: int


def region(model: FEModel, seeds: np.ndarray, fixed: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """(free nodes, elements) of the region around the ``seeds`` elements: the nodes of the
    seeds and of ``rings`` further element rings that are not ``fixed``, and every element
    touching one of them (the only elements their moves change)."""
    nodes = model.nodes_within(model.tets[seeds], rings)
    free = nodes[~fixed[nodes]]
    return free, present(model.node_elements.of_many(free), model.n_elements)


def _shape_gradients(rest_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E, 4, 3): the gradient of each corner's linear shape function over each element's rest
    shape (1/mm), so that ``S = sum_k x_k (x) D_k`` maps the rest shape to the deformed one and
    ``sigma = det S`` is the element's deformed-to-rest volume ratio."""
    p = rest_mm[tets]
    a0 = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)
    inv = np.linalg.inv(a0)  # rows: gradients of the shape functions of corners 1-3
    return np.ascontiguousarray(np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1), dtype=np.float64)


class _Energy:
    """The summed distortion of the region's elements as a function of its free node
    positions (flattened), with its gradient, evaluated by one compiled loop over the elements
    (:func:`iavca.mesh.kernels.untangling_energy`, 4 times faster than the numpy expressions it
    replaced); ``d`` (E, 4, 3) the elements' :func:`_shape_gradients`."""

    def __init__(self, nodes: np.ndarray, tets: np.ndarray, free: np.ndarray, shape_grads: np.ndarray):
        used, local_tets = np.unique(tets, return_inverse=True)
        self.local_tets = local_tets.reshape(tets.shape).T.copy()  # (4, E) into ``used``
        self.base = nodes[used].copy()  # (U, 3) positions of the region's nodes
        self.free = np.searchsorted(used, free)  # free nodes among ``used``
        self.n_used = len(used)
        self.d = shape_grads
        self.delta = 1.0
        self._grad = np.empty((self.n_used, 3))  # the gradient's buffer, rewritten at each call

    def positions(self, x: np.ndarray) -> np.ndarray:
        """(U, 3) the region's node positions with the free ones at ``x``."""
        nodes = self.base.copy()
        nodes[self.free] = x.reshape(-1, 3)
        return nodes

    def sigma(self, x: np.ndarray) -> np.ndarray:
        """(E,) deformed-to-rest volume ratio of each element, ``det S`` (its cofactor expansion)."""
        p = self.positions(x)
        corner = [p[self.local_tets[k]] for k in range(4)]  # (E, 3) each
        d = self.d
        s = [[sum(corner[k][:, i] * d[:, k, j] for k in range(4)) for j in range(3)] for i in range(3)]
        return (
            s[0][0] * (s[1][1] * s[2][2] - s[1][2] * s[2][1])
            + s[0][1] * (s[1][2] * s[2][0] - s[1][0] * s[2][2])
            + s[0][2] * (s[1][0] * s[2][1] - s[1][1] * s[2][0])
        )

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(the summed distortion, its gradient (3F,)) at free node positions ``x`` (3F,):
        one compiled pass over the elements (:func:`iavca.mesh.kernels.untangling_energy`)."""
        from .kernels import untangling_energy

        value = untangling_energy(self.positions(x), self.local_tets, self.d, self.delta, self._grad)
        return value, self._grad[self.free].ravel()


class _ContactPenalty:
    """The obstacles' penalty of :func:`untangle_region` (see the module docstring) for the
    free nodes ``free`` (F,) at ``nodes_mm`` (N, 3): the bones' planes are those where the nodes
    start, and ``planes`` (fixed) add theirs for the free nodes among theirs."""

    def __init__(
        self,
        obstacles: Obstacles | None,
        planes: Planes | None,
        nodes_mm: np.ndarray,
        free: np.ndarray,
        edges_mm: np.ndarray,
    ):
        edges = edges_mm[free]
        near, normals, offsets = [np.zeros(0, np.int64)], [np.zeros((0, 3))], [np.zeros(0)]
        if obstacles is not None:
            distances, nearest = obstacles.nearest(nodes_mm, free)
            close = np.flatnonzero(distances < CONTACT_NEAR_EDGES * edges)
            n, d = obstacles.planes(nodes_mm, free[close], nearest[close])
            near.append(close), normals.append(n), offsets.append(d)
        if planes is not None:
            row = np.full(len(nodes_mm), -1, np.int64)
            row[free] = np.arange(free.size)
            named = row[planes.which] >= 0
            near.append(row[planes.which[named]])
            normals.append(planes.normals[named]), offsets.append(planes.offsets[named])
        self.near = np.concatenate(near)
        self.normals = np.vstack(normals)
        # a node that starts on the inner side is held where it starts
        self.offsets = np.minimum(
            np.concatenate(offsets), np.einsum("ij,ij->i", self.normals, nodes_mm[free[self.near]])
        )
        self.edges = edges[self.near]

    def add_to(self, x: np.ndarray, grad: np.ndarray) -> float:
        """The penalty at free positions ``x`` (F, 3); adds its gradient to ``grad`` (F, 3) in place."""
        depth = (self.offsets - np.einsum("ij,ij->i", self.normals, x[self.near])) / self.edges
        past = depth > 0.0
        if not past.any():
            return 0.0
        grad[self.near[past]] -= (2.0 * CONTACT_WEIGHT * depth[past] / self.edges[past])[:, None] * self.normals[past]
        return CONTACT_WEIGHT * float(np.sum(depth[past] ** 2))


def untangle_region(
    model: FEModel,
    rest_mm: np.ndarray,
    fixed: np.ndarray,
    max_move_mm: np.ndarray,
    *,
    rings: int = 1,
    threshold: float | np.ndarray = 1e-3,
    stages: int = STAGES,
    iterations: int = ITERATIONS,
    sj: np.ndarray | None = None,
    origin_mm: np.ndarray | None = None,
    target: float | np.ndarray | None = None,
    obstacles: Obstacles | None = None,
    edges_mm: np.ndarray | None = None,
    delta: float | None = None,
    memory: int = MEMORY,
    planes: Planes | None = None,
) -> UntangleResult:
    """Untangle the elements of ``model`` (its nodes: the deformed positions) whose scaled
    Jacobian is below ``threshold``, moving the free nodes around them.

    :param rest_mm: (N, 3) rest positions; their element shapes are the solver's targets.
    :param fixed: (N,) bool, nodes that never move.
    :param max_move_mm: (N,) each free node stays within this distance of where it starts (of
        ``origin_mm`` (N, 3) if given: where an earlier pass started; the nodes must be inside).
    :param rings: element rings around the inverted elements whose free nodes move.
    :param threshold: the scaled Jacobian below which an element seeds the region (one, or (M,)
        per element).
    :param target: the scaled Jacobian every element of the region should reach (one or (M,);
        default ``threshold``): the solve stops once none is below it, and the result counts
        the elements below it (e.g. lower for elements that were that poor at rest already).
    :param stages: solves with a shrinking ``delta``, each of at most ``iterations`` L-BFGS-B
        iterations; a solve stops early once no element of the region is below ``target``, and
        the stages stop after one that leaves more elements below it than the best before.
    :param sj: (M,) the scaled Jacobians of ``model`` if already known.
    :param obstacles: the posed bones to keep the free nodes out of (see the module
        docstring), with ``edges_mm`` (N,) the nodes' mean edge lengths.
    :param planes: fixed planes some free nodes must stay on the outer side of (with
        ``edges_mm``), as the bones' are kept.
    :param delta: the first stage's ``delta``, instead of Escobar et al.'s choice (which is
        ``EPSILON`` for a region with nothing inverted). A small one makes the objective a
        barrier against inverting an element: with ``delta`` 1e-3 an inverted, nearly flat
        element costs less than one at its rest shape, so a solve over many poor elements
        can trade one element's inversion for the others' gain.
    :param memory: the corrections L-BFGS-B keeps (``maxcor``): fewer make each iteration
        cheaper (its bounded step costs ~O(memory x unknowns)).
    """
    nodes = model.nodes_mm
    sj = scaled_jacobians(nodes, model.tets) if sj is None else sj
    target = np.broadcast_to(np.asarray(threshold if target is None else target, dtype=float), sj.shape)
    seeds = np.flatnonzero(sj < threshold)
    free, elements = region(model, seeds, fixed, rings) if seeds.size else (np.zeros(0, int), np.zeros(0, int))
    if not free.size:
        bad = int(np.count_nonzero(sj < target))
        return UntangleResult(nodes.copy(), sj.copy(), 0, 0, bad, bad)
    tets, limit = model.tets[elements], target[elements]
    energy = _Energy(nodes, tets, free, _shape_gradients(rest_mm, tets))
    start = nodes[free].ravel()
    scale = np.repeat(
        np.maximum(max_move_mm[free], 1e-9), 3
    )  # unknowns in units of each node's bound: all alike for L-BFGS
    centre = np.zeros_like(start) if origin_mm is None else (origin_mm[free].ravel() - start) / scale
    half = 1.0 / np.sqrt(3.0)  # a box inside the ball of the bound
    bounds = list(zip(np.minimum(centre - half, 0.0), np.maximum(centre + half, 0.0)))

    penalty = (
        _ContactPenalty(obstacles, planes, nodes, free, edges_mm)
        if obstacles is not None or planes is not None
        else None
    )

    def scaled(y: np.ndarray) -> tuple[float, np.ndarray]:
        x = start + scale * y
        value, grad = energy(x)
        if penalty is not None:
            value += penalty.add_to(x.reshape(-1, 3), grad.reshape(-1, 3))
        return value, grad * scale

    def below(y: np.ndarray) -> int:
        return int(np.sum(scaled_jacobians(energy.positions(start + scale * y), energy.local_tets.T) < limit))

    done = [0]  # iterations so far

    def stop_when_untangled(y: np.ndarray) -> None:
        done[0] += 1
        if done[0] % CHECK_EVERY == 0 and not below(y):
            raise StopIteration

    before = int(np.sum(sj[elements] < limit))
    y = np.zeros_like(start)
    best, best_bad = y, before
    sigma_min = float(energy.sigma(start).min())
    energy.delta = float(np.sqrt(EPSILON * (EPSILON - min(sigma_min, 0.0)))) if delta is None else float(delta)
    for stage in range(stages):
        found = minimize(
            scaled,
            y,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            callback=stop_when_untangled,
            options={"maxiter": iterations, "maxcor": memory},
        )
        y = found.x
        bad = below(y)
        log.debug(
            "untangling stage %d: delta %.2e, %d iterations, %d elements below the threshold",
            stage,
            energy.delta,
            found.nit,
            bad,
        )
        if bad > best_bad and stage:
            break  # a smaller delta made it worse (male_average's squat: 21, then 42 and 79 below)
        if bad <= best_bad:
            best, best_bad = y, bad
        if not bad:
            break
        energy.delta *= DELTA_SHRINK
    best = start + scale * best
    out = nodes.copy()
    out[free] = best.reshape(-1, 3)
    sj_after = sj.copy()
    sj_after[elements] = scaled_jacobians(out, tets)
    log.info(
        "untangling: %d free nodes, %d elements; below the threshold: %d -> %d",
        free.size,
        elements.size,
        before,
        best_bad,
    )
    return UntangleResult(out, sj_after, int(free.size), int(elements.size), before, best_bad)
