"""Vertex relocation of needle and sliver elements: the targeted node moves that lift what an
explicit solver's time step cannot take (smallest altitude or dihedral below a bound) without
changing the mesh's connectivity.

Each free node of an element below the bounds is moved, one at a time, to the best of a few
trial positions (26 directions and the normal of its worst element's opposite face, at
decreasing steps), judged over its star (the elements around it) by, in this order:

1. the worst element's shape, ``q = min(altitude / a0, dihedral / d0, 1)`` (inverted:
   negative), which must rise;
2. then, at an equal worst, fewer elements of the star below 1;
3. then the mean ``q`` of the star;

among the trials that leave every element of the star that met the aim still meeting the
bounds (the aim is the bounds raised by a margin: no new needle is made to mend another) and
every scaled Jacobian at least 0.8 of the smaller of its own and 0.05 (an element may fall
below 0.2, which the callers' share of such elements bounds, but not towards degenerate). So
no element inverts and none ends worse than the worst of the star it was in. Each node stays
within its own bound of where it started (``max_move_mm``). This is Freitag-style local optimisation of the
star's minimum, by pattern search rather than by gradients (the measures are not smooth where
their minimum switches element).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .metrics import corner_measures, needle_elements

log = logging.getLogger(__name__)

#: Trial steps, in units of the altitude bound: a needle is mended by moving a node by about
#: the bound; the smaller steps settle it where a larger one overshoots.
STEPS = (1.0, 0.5, 0.25, 0.12, 0.06)
#: A move may lower an element's scaled Jacobian to SJ_SHARE of the smaller of its own and
#: SJ_FLOOR, no further: a needle's neighbours trade some shape for its lift (a few per cent of
#: a poor element's at most, each node moving a few times), none is pushed to degenerate.
SJ_FLOOR = 0.05
SJ_SHARE = 0.8
#: The 26 directions of a 3 x 3 x 3 stencil, unit length.
_GRID = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float
)
DIRECTIONS = _GRID / np.linalg.norm(_GRID, axis=1, keepdims=True)


@dataclass(frozen=True)
class Relocated:
    """Nodes (N, 3) mm after :func:`relocate_needles`; the elements below the aim before and
    after, the nodes moved and the rounds run."""

    nodes_mm: np.ndarray
    needles_before: int
    needles_after: int
    moved_nodes: int
    rounds: int


def star_shapes(nodes: np.ndarray, tets: np.ndarray, a0: float, d0: float) -> tuple[np.ndarray, np.ndarray]:
    """((..., E) q, (..., E) scaled Jacobian) of elements ``tets`` (E, 4) at positions ``nodes``
    (..., N, 3); q = min(altitude / a0, dihedral / d0, 1), negative when inverted."""
    p = np.moveaxis(nodes[..., tets, :], -2, 0)  # (4, ..., E, 3)
    alt, dih, sj = corner_measures(p.reshape(4, -1, 3))
    q = np.minimum.reduce([alt / a0, dih / d0, np.ones_like(alt)])
    flat = alt <= 0
    q[flat] = -1.0 + np.minimum(alt[flat], 0.0)  # inverted or flat: worse than any shape
    return q.reshape(p.shape[1:-1]), sj.reshape(p.shape[1:-1])


def allowed_trials(q: np.ndarray, sj: np.ndarray, q0: np.ndarray, sj0: np.ndarray, keep: float = 1.0) -> np.ndarray:
    """(T,) bool: the trials (rows of ``q``, ``sj`` (T, E), :func:`star_shapes` of a star
    moved) that keep every element that met the aim now (``q0`` (E,) >= 1) at ``q >= keep``,
    invert none and keep every scaled Jacobian at least :data:`SJ_SHARE` of the smaller of
    its own now (``sj0`` (E,)) and :data:`SJ_FLOOR`: the rules of every node move here and in
    :func:`iavca.mesh.selfcontact.uncross_skin`."""
    allowed = np.all(q[:, q0 >= 1.0] >= keep, axis=1)
    return allowed & np.all(sj >= SJ_SHARE * np.minimum(sj0, SJ_FLOOR), axis=1) & np.all(sj > 0, axis=1)


def _best(q: np.ndarray, sj: np.ndarray, q0: np.ndarray, sj0: np.ndarray, keep: float) -> int | None:
    """The best trial (rows of ``q``, ``sj`` (T, E)) better than the current star (``q0``,
    ``sj0`` (E,)) by the module's order, among those :func:`allowed_trials` allows; None if
    there is none."""
    allowed = allowed_trials(q, sj, q0, sj0, keep)
    worst, count, mean = q.min(axis=1), -(q < 1.0).sum(axis=1), q.mean(axis=1)
    w0, c0, m0 = q0.min(), -(q0 < 1.0).sum(), q0.mean()
    tol = 1e-12
    better = allowed & (
        (worst > w0 + tol) | ((np.abs(worst - w0) <= tol) & ((count > c0) | ((count == c0) & (mean > m0 + tol))))
    )
    if not better.any():
        return None
    idx = np.flatnonzero(better)
    return int(idx[np.lexsort((mean[idx], count[idx], worst[idx]))[-1]])


def relocate_needles(
    nodes_mm: np.ndarray,
    tets: np.ndarray,
    node_elements,
    movable: np.ndarray,
    max_move_mm: np.ndarray,
    *,
    min_altitude_mm: float,
    min_dihedral_deg: float,
    origin_mm: np.ndarray | None = None,
    rounds: int = 6,
    elements: np.ndarray | None = None,
    aim: float = 1.0,
) -> Relocated:
    """Move free nodes of the elements below the bounds to lift them (see the module docstring).

    :param nodes_mm: (N, 3) positions; ``tets`` (M, 4) positively oriented.
    :param node_elements: each node's elements (:attr:`iavca.mesh.model.FEModel.node_elements`,
        an :class:`~iavca.mesh.model.Adjacency`).
    :param movable: (N,) bool, the nodes that may move; ``max_move_mm`` (N,) how far each may
        end from ``origin_mm`` (default: where it starts).
    :param rounds: passes over the nodes of the elements still below the bounds.
    :param aim: the bounds the nodes are moved for are ``aim`` times the given ones (>= 1): an
        element that met the aim may fall back to the bounds, never below.
    :param elements: (K,) the elements to look for needles in (default all; e.g. a posed
        frame's elements below the aim), grown by the elements around every node moved: only
        they change.
    """
    nodes = np.array(nodes_mm, dtype=np.float64)
    origin = nodes.copy() if origin_mm is None else np.asarray(origin_mm, dtype=np.float64)
    keep = 1.0 / float(aim)
    a0, d0 = float(aim * min_altitude_mm), float(np.radians(aim * min_dihedral_deg))
    scope = np.arange(len(tets)) if elements is None else np.asarray(elements, dtype=np.int64)

    def needles() -> np.ndarray:  # the scope grows by the stars of the nodes moved (only they change)
        return scope[needle_elements(nodes, tets[scope], a0, d0)]

    before = needles()
    left, moved, passes = before, set(), 0
    while passes < rounds:
        passes += 1
        candidates = np.unique(tets[left])
        candidates = candidates[movable[candidates]]
        if not candidates.size:
            break
        changed = False
        for v in candidates:
            star = tets[node_elements.of(v)]
            q, sj = star_shapes(nodes, star, a0, d0)
            if q.min() >= 1.0:
                continue
            worst = star[int(np.argmin(q))]
            face = worst[worst != v]
            normal = np.cross(nodes[face[1]] - nodes[face[0]], nodes[face[2]] - nodes[face[0]])
            if np.dot(normal, nodes[v] - nodes[face[0]]) < 0:
                normal = -normal
            length = np.linalg.norm(normal)
            dirs = DIRECTIONS if length == 0 else np.vstack([normal / length, DIRECTIONS])
            trials = (nodes[v] + a0 * np.asarray(STEPS)[:, None, None] * dirs[None]).reshape(-1, 3)
            trials = trials[np.linalg.norm(trials - origin[v], axis=1) <= max_move_mm[v]]
            if not len(trials):
                continue
            local = np.unique(star)
            sub = np.searchsorted(local, star)
            pos = np.repeat(nodes[local][None], len(trials), axis=0)  # (T, L, 3) the star's nodes per trial
            pos[:, np.searchsorted(local, v)] = trials
            pick = _best(*star_shapes(pos, sub, a0, d0), q, sj, keep)
            if pick is not None:
                nodes[v] = trials[pick]
                moved.add(int(v))
                changed = True
                if elements is not None:
                    scope = np.union1d(scope, node_elements.of(v))
        left = needles()
        if not left.size or not changed:
            break
    log.info("needle elements relocated: %d -> %d (%d nodes moved)", before.size, left.size, len(moved))
    return Relocated(nodes, int(before.size), int(left.size), len(moved), passes)
