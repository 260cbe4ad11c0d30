"""Quality-improving smoothing of free nodes: sliver removal after meshing, and repair of a
deformed frame (the pipeline's quality gate).

:func:`improve_quality` moves each free node of a poor element towards the centroid of its
neighbours, keeping a move only when the worst scaled Jacobian of the elements around the node
gets better (a "smart" Laplacian). All candidate moves of a sweep are evaluated at once;
moves that would worsen an element shared with another moved node are undone. Fixed nodes
(the skin, interfaces between tissues, bones) never move, so surfaces and labels are kept.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .model import FEModel
from .quality import _sj_from_corners, scaled_jacobians

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SmoothingResult:
    """Node positions after smoothing, and the figures before and after."""

    nodes_mm: np.ndarray
    moved: int
    sweeps: int
    below_before: int
    below_after: int
    min_before: float
    min_after: float


def interface_nodes(model: FEModel) -> np.ndarray:
    """(N,) bool: nodes on the boundary or shared by elements of different labels."""
    out = np.zeros(model.n_nodes, bool)
    out[model.boundary_nodes] = True
    adj = model.node_elements
    labels = model.labels[adj.indices]
    starts = adj.indptr[:-1]
    lo = np.minimum.reduceat(labels, starts[adj.counts() > 0]) if len(labels) else labels
    hi = np.maximum.reduceat(labels, starts[adj.counts() > 0]) if len(labels) else labels
    has = np.flatnonzero(adj.counts() > 0)
    out[has[lo != hi]] = True
    return out


def _star_min(nodes: np.ndarray, tets: np.ndarray, pair_node: np.ndarray, pair_tet: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Scaled Jacobian of each (node, tet) pair with the node placed at ``position`` (P, 3)."""
    corners = nodes[tets[pair_tet]]  # (P, 4, 3)
    slot = tets[pair_tet] == pair_node[:, None]
    corners[slot] = position
    return _sj_from_corners(np.transpose(corners, (1, 0, 2)))


def improve_quality(model: FEModel, fixed: np.ndarray, *, threshold: float = 0.2, sweeps: int = 10, relax: tuple[float, ...] = (1.0, 0.5, 0.25)) -> SmoothingResult:
    """Smooth the free nodes of elements with a scaled Jacobian below ``threshold``.

    :param fixed: (N,) bool, nodes that must not move.
    :param relax: fractions of the way to the neighbour centroid tried, in order.
    """
    nodes = model.nodes_mm.copy()
    tets = model.tets
    adj = model.node_elements
    sj = scaled_jacobians(nodes, tets)
    below_before, min_before = int(np.sum(sj < threshold)), float(sj.min())
    moved_any = np.zeros(model.n_nodes, bool)
    done = 0
    for done in range(1, sweeps + 1):
        bad = sj < threshold
        candidates = np.unique(tets[bad])
        candidates = candidates[~fixed[candidates]]
        if not candidates.size:
            break
        counts = adj.counts()[candidates]
        pair_node = np.repeat(candidates, counts)
        pair_tet = np.concatenate([adj.of(c) for c in candidates])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        current = np.minimum.reduceat(sj[pair_tet], starts)
        # neighbour centroid: mean of the other corners of the node's elements
        others = nodes[tets[pair_tet]].sum(axis=1) - nodes[pair_node]
        centroid = np.add.reduceat(others, starts) / (3.0 * counts[:, None])
        best = nodes[candidates].copy()
        best_q = current.copy()
        for f in relax:
            trial = nodes[candidates] + f * (centroid - nodes[candidates])
            q = np.minimum.reduceat(_star_min(nodes, tets, pair_node, pair_tet, np.repeat(trial, counts, axis=0)), starts)
            better = q > best_q + 1e-9
            best[better] = trial[better]
            best_q[better] = q[better]
        move = best_q > current + 1e-9
        if not move.any():
            break
        old = nodes.copy()
        nodes[candidates[move]] = best[move]
        new_sj = scaled_jacobians(nodes, tets)
        # undo moves around elements that got worse through two nodes moving at once
        worse = np.flatnonzero((new_sj < sj - 1e-9) & (new_sj < threshold))
        if worse.size:
            undo = np.unique(tets[worse])
            nodes[undo] = old[undo]
            new_sj = scaled_jacobians(nodes, tets)
        moved_any |= np.any(nodes != old, axis=1)
        sj = new_sj
    result = SmoothingResult(nodes, int(moved_any.sum()), done, below_before, int(np.sum(sj < threshold)), min_before, float(sj.min()))
    log.info("smoothing: %d nodes moved in %d sweeps; elements below %.2f: %d -> %d; min scaled Jacobian %.3f -> %.3f",
             result.moved, result.sweeps, threshold, result.below_before, result.below_after, result.min_before, result.min_after)
    return result
