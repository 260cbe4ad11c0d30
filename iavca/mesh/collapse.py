"""Edge collapse of needle elements: the targeted removal of what a mesher leaves too thin
for an explicit solver's time step.

An element whose smallest altitude (or dihedral angle) is below the bound and that node moves
cannot mend (all its nodes on interfaces between tissues, e.g. a wedge of soft tissue where
two structures nearly touch) loses one of its short edges: the edge's node ``b`` is merged
into its other node ``a``, the elements around the edge vanish and the others around ``b``
take ``a`` instead. A collapse is kept only when

* ``b`` is not fixed and the edge lies on every interface and boundary ``b`` lies on (the
  edge's elements carry all the labels around ``b``, which ``a`` has too; if ``b`` is on the
  boundary, a face of the edge's elements is), so that every surface keeps its place up to
  the short edge's length;
* no element around it inverts, the smallest altitude around ``a`` afterwards is larger than
  around the edge before, and the smallest dihedral and scaled Jacobian are no worse than
  before or than the bounds;
* the mesh stays a manifold there: no two elements with the same nodes, no face shared by
  more than two elements.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .metrics import altitudes, min_max_dihedral, needle_elements, scaled_jacobians, signed_volumes
from .quality import SJ_THRESHOLD
from .topology import OPPOSITE_FACES, TET_EDGES, readonly

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Collapsed:
    """A mesh after :func:`collapse_needles`: its nodes renumbered without the merged ones."""

    nodes_mm: np.ndarray  # (N', 3)
    tets: np.ndarray  # (M', 4)
    labels: np.ndarray  # (M',)
    new_of_old: np.ndarray  # (N,) each old node's new index, -1 for a merged node
    collapses: int
    needles_before: int
    needles_after: int


def _worst(nodes_mm: np.ndarray, tets: np.ndarray) -> tuple[float, float, float, bool]:
    """(smallest altitude, smallest dihedral, smallest scaled Jacobian, any inverted) of ``tets``."""
    if not len(tets):
        return np.inf, np.inf, np.inf, False
    inverted = bool(np.any(signed_volumes(nodes_mm, tets) <= 0))
    return (
        float(altitudes(nodes_mm, tets).min()),
        float(min_max_dihedral(nodes_mm, tets)[0].min()),
        float(scaled_jacobians(nodes_mm, tets).min()),
        inverted,
    )


def _manifold(region: np.ndarray, around: np.ndarray) -> bool:
    """Whether the elements ``region`` (R, 4) together with their neighbours ``around`` (A, 4)
    have no duplicate element and no face in more than two elements."""
    elements = np.sort(region, axis=1)
    if len(np.unique(elements, axis=0)) < len(elements) or np.any(elements[:, 1:] == elements[:, :-1]):
        return False
    faces = np.sort(np.vstack([region, around])[:, OPPOSITE_FACES].reshape(-1, 3), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    return bool(counts.max(initial=0) <= 2)


def collapse_needles(
    nodes_mm: np.ndarray,
    tets: np.ndarray,
    labels: np.ndarray,
    fixed: np.ndarray,
    on_boundary: np.ndarray,
    *,
    min_altitude_mm: float,
    min_dihedral_deg: float,
    rounds: int = 3,
) -> Collapsed:
    """Collapse a short edge of each needle element where that keeps the mesh valid (module
    docstring); ``fixed`` (N,) bool nodes are never merged away, ``on_boundary`` (N,) bool
    marks the skin. Returns the mesh with merged nodes removed."""
    nodes_mm = np.asarray(nodes_mm, float)
    tets = np.array(tets, np.int64)
    alive = np.ones(len(tets), bool)
    min_dihedral = np.radians(min_dihedral_deg)
    before = needle_elements(nodes_mm, tets, min_altitude_mm, min_dihedral)
    bad, collapses = before, 0
    for _ in range(rounds):
        if not bad.size:
            break
        live = np.flatnonzero(alive)
        # node -> live elements, rebuilt each round (collapses within a round update it)
        ring: dict[int, set[int]] = {}
        for e in live:
            for n in tets[e]:
                ring.setdefault(int(n), set()).add(int(e))
        done = 0
        for e in bad:
            if not alive[e]:
                continue
            ends = tets[e][TET_EDGES]  # (6, 2) the element's edges, shortest first
            for a, b in ends[np.argsort(np.linalg.norm(nodes_mm[ends[:, 0]] - nodes_mm[ends[:, 1]], axis=1))]:
                if _try_collapse(nodes_mm, tets, labels, alive, ring, fixed, on_boundary, a, b, min_dihedral):
                    done += 1
                    break
        collapses += done
        if not done:
            break
        live = np.flatnonzero(alive)
        bad = live[needle_elements(nodes_mm, tets[live], min_altitude_mm, min_dihedral)]
    tets, labels = tets[alive], np.asarray(labels)[alive]
    used = np.zeros(len(nodes_mm), bool)
    used[tets.ravel()] = True
    new_of_old = np.full(len(nodes_mm), -1, np.int64)
    new_of_old[used] = np.arange(int(used.sum()))
    out_nodes, out_tets = nodes_mm[used], new_of_old[tets]
    after = needle_elements(out_nodes, out_tets, min_altitude_mm, min_dihedral)
    log.info(
        "edge collapse: %d collapses, elements below %.2f mm or %.1f deg: %d -> %d",
        collapses,
        min_altitude_mm,
        min_dihedral_deg,
        before.size,
        after.size,
    )
    return Collapsed(
        readonly(out_nodes),
        readonly(out_tets),
        readonly(labels),
        readonly(new_of_old),
        collapses,
        int(before.size),
        int(after.size),
    )


def _on_skin_edge(tets, ring, shared: set[int], a: int, b: int) -> bool:
    """Whether the edge (a, b) has a boundary face: a face of one of its elements ``shared``
    that no other live element has."""
    for t in shared:
        for c in tets[t]:
            c = int(c)
            if c not in (a, b) and len(ring[a] & ring[b] & ring[c]) == 1:
                return True
    return False


def _better(before: tuple, after: tuple, min_dihedral: float) -> bool:
    """A collapse's region afterwards: a larger smallest altitude, and a smallest dihedral and
    scaled Jacobian no worse than before or than the bounds (``min_dihedral``, SJ_THRESHOLD)."""
    return (
        after[0] > before[0] and after[1] >= min(before[1], min_dihedral) and after[2] >= min(before[2], SJ_THRESHOLD)
    )


def _try_collapse(nodes_mm, tets, labels, alive, ring, fixed, on_boundary, u: int, v: int, min_dihedral: float) -> bool:
    """Merge ``v`` into ``u`` or ``u`` into ``v`` (the first direction the rules allow);
    updates ``tets``, ``alive`` and ``ring`` in place when kept."""
    for a, b in ((int(u), int(v)), (int(v), int(u))):
        if fixed[b] or (on_boundary[b] and not on_boundary[a]):
            continue
        around_a, around_b = ring.get(a, set()), ring.get(b, set())
        shared = around_a & around_b
        labels_b = {int(labels[t]) for t in around_b}
        # the edge lies on every interface b lies on (its elements carry all of b's labels), and
        # on the skin if b is on it (a face of the edge's elements in no other element)
        if {int(labels[t]) for t in shared} != labels_b or not labels_b <= {int(labels[t]) for t in around_a}:
            continue
        if on_boundary[b] and not _on_skin_edge(tets, ring, shared, a, b):
            continue
        moved = sorted(around_b - shared)
        old_region = np.array(sorted(around_a | around_b))
        new_tets = tets[moved].copy()
        new_tets[new_tets == b] = a
        region_new = np.vstack([tets[sorted(around_a - shared)].reshape(-1, 4), new_tets.reshape(-1, 4)])
        worst_before = _worst(nodes_mm, tets[old_region])
        worst_after = _worst(nodes_mm, region_new)
        if worst_after[3] or not _better(worst_before, worst_after, min_dihedral):
            continue
        neighbours = {t for n in np.unique(region_new) for t in ring.get(int(n), set())} - set(old_region.tolist())
        if not _manifold(region_new, tets[sorted(neighbours)] if neighbours else np.zeros((0, 4), np.int64)):
            continue
        for t in shared:
            alive[t] = False
            for n in tets[t]:
                ring[int(n)].discard(t)
        tets[moved] = new_tets
        for t in moved:
            ring[a].add(t)
        ring.pop(b, None)
        return True
    return False
