"""Quality-improving smoothing of free nodes: sliver removal after meshing, and repair of a
deformed frame (the pipeline's quality gate).

:func:`improve_quality` moves each free node of a poor element towards the centroid of its
neighbours, keeping a move only when the worst scaled Jacobian of the elements around the node
gets better (a "smart" Laplacian). All candidate moves of a sweep are evaluated at once;
where moves of nodes sharing an element worsen it, all of them but the one that gained most
are undone, again until no element is worse (an undo can leave an element with other moved
nodes only, a combination no trial saw), so no element ends a sweep worse than it began it
below the threshold. Fixed nodes
(the skin, interfaces between tissues, bones) never move, so surfaces and labels are kept.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .metrics import _sj_from_corners, scaled_jacobians
from .model import FEModel
from .topology import OPPOSITE_FACES, present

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
    out = model.on_boundary.copy()
    adj = model.node_elements
    labels = model.labels[adj.indices]
    starts = adj.indptr[:-1]
    lo = np.minimum.reduceat(labels, starts[adj.counts() > 0]) if len(labels) else labels
    hi = np.maximum.reduceat(labels, starts[adj.counts() > 0]) if len(labels) else labels
    has = np.flatnonzero(adj.counts() > 0)
    out[has[lo != hi]] = True
    return out


def interface_faces(tets: np.ndarray, labels: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces on the boundary or between elements of different ``labels`` (M,):
    ((F, 3) node indices, ordered as in their first tet (outward from it), (F,) that tet's
    label, (F,) the other tet's label or -1 on the boundary)."""
    faces = tets[:, OPPOSITE_FACES].reshape(-1, 3)
    owner = np.repeat(np.arange(len(tets)), 4)
    if n_nodes < 2**21:  # each face's sorted nodes as one int64 key, sorted the same way as the rows
        from .kernels import face_keys

        key = face_keys(np.ascontiguousarray(tets, dtype=np.int64), n_nodes, OPPOSITE_FACES)
        order = np.argsort(key, kind="stable")
        key = key[order]
        same = key[1:] == key[:-1]
    else:
        key = np.sort(faces, axis=1)
        order = np.lexsort(key.T[::-1])
        key = key[order]
        same = np.all(key[1:] == key[:-1], axis=1)
    faces, owner = faces[order], owner[order]
    first = np.ones(len(key), bool)
    first[1:] = ~same
    twin = np.full(len(key), -1)
    twin[:-1][same] = np.arange(1, len(key))[same]
    keep = first & ((twin < 0) | (labels[owner] != labels[owner[np.maximum(twin, 0)]]))
    other = np.where(twin[keep] < 0, -1, labels[owner[np.maximum(twin[keep], 0)]])
    return faces[keep], labels[owner[keep]], other


def interface_normals(
    model: FEModel,
    *,
    max_angle_deg: float = 35.0,
    materials: np.ndarray | None = None,
    faces: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(N, 3) unit normals of the nodes that may slide along the one interface they lie on.

    Interfaces are the boundary and the faces between elements of different labels. A node on
    exactly one interface (one pair of labels) whose face normals stay within ``max_angle_deg``
    of their mean gets that mean; interior nodes get 0; nodes where interfaces meet or bend
    sharply get NaN (they must stay fixed). Positive-volume elements are assumed.

    :param materials: (M,) int per element, used instead of the labels to find interfaces
        (e.g. skin, fat and muscle as one material: their depth split is no surface).
    :param faces: :func:`interface_faces` of these materials, if already found (they depend
        on the topology only: every pose of one mesh shares them).
    """
    if faces is None:
        labels = model.labels if materials is None else np.asarray(materials)
        faces = interface_faces(model.tets, labels, model.n_nodes)
    f, lo_label, hi_label = faces
    # orient every face of one interface the same way: from the lower label to the higher
    flip = hi_label > lo_label
    pair = np.where(flip, lo_label * 1000 + hi_label, hi_label * 1000 + lo_label).astype(np.int64)
    p = model.nodes_mm[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n *= np.where(flip, -1.0, 1.0)[:, None]
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    node = f.ravel()
    pair3 = np.repeat(pair, 3)
    normal3 = np.repeat(n, 3, axis=0)
    out = np.zeros((model.n_nodes, 3))
    mean = np.zeros((model.n_nodes, 3))
    np.add.at(mean, node, normal3)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True) + 1e-300
    bad = np.zeros(model.n_nodes, bool)
    pmin = np.full(model.n_nodes, np.iinfo(np.int64).max)
    pmax = np.full(model.n_nodes, np.iinfo(np.int64).min)
    np.minimum.at(pmin, node, pair3)
    np.maximum.at(pmax, node, pair3)
    on = pmax >= pmin
    bad[on & (pmin != pmax)] = True
    cos = np.einsum("ij,ij->i", normal3, mean[node])
    np.logical_or.at(bad, node, cos < np.cos(np.radians(max_angle_deg)))
    out[on] = mean[on]
    out[bad] = np.nan
    return out


def mean_edge_lengths(model: FEModel) -> np.ndarray:
    """(N,) mean over the elements around each node of their mean edge length (mm; 0 for a
    node in none), :func:`iavca.mesh.kernels.mean_edge_lengths`."""
    from .kernels import mean_edge_lengths as compiled

    return compiled(
        np.ascontiguousarray(model.nodes_mm, dtype=np.float64), np.ascontiguousarray(model.tets, dtype=np.int64)
    )


def _lift_directions(
    nodes: np.ndarray, tets: np.ndarray, sj: np.ndarray, pair_node: np.ndarray, pair_tet: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each candidate node: the unit normal of the face opposite it in its worst element,
    pointing towards the node (moving along it raises that element), and the star's mean edge
    length (the step scale)."""
    group = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(pair_tet))))
    worst_pos = np.lexsort((sj[pair_tet], group))[starts]
    tet = tets[pair_tet[worst_pos]]
    node = pair_node[worst_pos]
    other = np.sort(np.where(tet == node[:, None], -1, tet), axis=1)[:, 1:]  # the opposite face
    a, b, c = (nodes[other[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-300
    side = np.einsum("ij,ij->i", nodes[node] - a, normal)
    normal *= np.where(side < 0, -1.0, 1.0)[:, None]
    edges = np.linalg.norm(nodes[tets[pair_tet]] - nodes[pair_node][:, None, :], axis=2).sum(axis=1) / 3.0
    scale = np.add.reduceat(edges, starts) / np.diff(np.append(starts, len(pair_tet)))
    return normal, scale


def _trials(nodes, tets, sj, candidates, pair_node, pair_tet, starts, centroid, relax, rng, n_random):
    """Candidate positions (C, 3) for the nodes, tried in turn: part of the way to the
    neighbour centroid, steps lifting the node off its worst element's opposite face, then
    ``n_random`` random steps of up to 0.4 of the star's mean edge (a random search that
    frees nodes the first two leave stuck)."""
    here = nodes[candidates]
    for f in relax:
        yield here + f * (centroid - here)
    normal, scale = _lift_directions(nodes, tets, sj, pair_node, pair_tet, starts)
    for step in (0.3, 0.15, 0.07, 0.03):
        yield here + step * scale[:, None] * normal
    for _ in range(n_random):
        direction = rng.normal(size=here.shape)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        yield here + direction * (rng.uniform(0.0, 0.4, size=(len(here), 1)) * scale[:, None])


def improve_quality(
    model: FEModel,
    fixed: np.ndarray,
    *,
    threshold: float = 0.2,
    sweeps: int = 10,
    relax: tuple[float, ...] = (1.0, 0.5, 0.25),
    normals: np.ndarray | None = None,
    n_random: int = 16,
    seed: int = 0,
    max_move_mm: np.ndarray | None = None,
) -> SmoothingResult:
    """Smooth the free nodes of elements with a scaled Jacobian below ``threshold``.

    :param fixed: (N,) bool, nodes that must not move.
    :param relax: fractions of the way to the neighbour centroid tried, in order.
    :param normals: (N, 3) from :func:`interface_normals`: nodes with a nonzero normal move only
        in the plane normal to it (they slide along their interface), NaN rows are fixed.
    :param n_random: random trial moves per node and sweep (``seed`` makes them repeatable).
    :param max_move_mm: (N,) no node ends farther than this from where it started (``inf``: no
        bound).
    """
    rng = np.random.default_rng(seed)
    if normals is not None:
        fixed = fixed | np.isnan(normals).any(axis=1)
        normals = np.nan_to_num(normals)
    from .kernels import star_min

    nodes = model.nodes_mm.copy()
    origin = model.nodes_mm
    tets = model.tets
    tets64 = np.ascontiguousarray(tets, dtype=np.int64)
    adj = model.node_elements
    sj = scaled_jacobians(nodes, tets)
    below_before, min_before = int(np.sum(sj < threshold)), float(sj.min())
    moved_any = np.zeros(model.n_nodes, bool)
    done = 0
    for done in range(1, sweeps + 1):  # noqa: B007 - after the loop: how many sweeps ran
        bad = sj < threshold
        candidates = present(tets[bad], model.n_nodes)
        candidates = candidates[~fixed[candidates]]
        if not candidates.size:
            break
        counts = adj.counts()[candidates]
        pair_node = np.repeat(candidates, counts)
        pair_tet = adj.of_many(candidates)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        current = np.minimum.reduceat(sj[pair_tet], starts)
        # neighbour centroid: mean of the other corners of the node's elements
        others = nodes[tets[pair_tet]].sum(axis=1) - nodes[pair_node]
        centroid = np.add.reduceat(others, starts) / (3.0 * counts[:, None])
        best = nodes[candidates].copy()
        best_q = current.copy()
        for trial in _trials(nodes, tets, sj, candidates, pair_node, pair_tet, starts, centroid, relax, rng, n_random):
            if normals is not None:  # keep sliding nodes on their interface's tangent plane
                step = trial - nodes[candidates]
                nrm = normals[candidates]
                trial = nodes[candidates] + step - np.einsum("ij,ij->i", step, nrm)[:, None] * nrm
            q = np.empty(len(candidates))
            star_min(nodes, tets64, candidates, pair_tet, starts, np.ascontiguousarray(trial, dtype=np.float64), q)
            if max_move_mm is not None:
                q[np.linalg.norm(trial - origin[candidates], axis=1) > max_move_mm[candidates]] = -np.inf
            better = q > best_q + 1e-9
            best[better] = trial[better]
            best_q[better] = q[better]
        move = best_q > current + 1e-9
        if not move.any():
            break
        movers = candidates[move]
        old = nodes[movers].copy()
        nodes[movers] = best[move]
        around = present(adj.of_many(movers), len(tets))
        new_sj = sj.copy()
        new_sj[around] = scaled_jacobians(nodes, tets[around])
        # undo moves around elements that got worse through two nodes moving at once: in each
        # such element all its moved nodes but the one whose move gained most, until none is
        # worse (an undo can leave an element with other moved nodes only, which no trial saw)
        gain = np.full(model.n_nodes, -np.inf)
        gain[movers] = (best_q - current)[move]
        moving = np.zeros(model.n_nodes, bool)
        moving[movers] = True
        while True:
            worse = around[(new_sj[around] < sj[around] - 1e-9) & (new_sj[around] < threshold)]
            if not worse.size:
                break
            corners = tets[worse]
            still = moving[corners]
            ranked = np.where(still, gain[corners], -np.inf)
            keep = np.argmax(ranked, axis=1)
            back = still.copy()
            several = still.sum(axis=1) >= 2
            back[np.flatnonzero(several), keep[several]] = False
            undo = np.unique(corners[back])
            moving[undo] = False
            nodes[undo] = old[np.searchsorted(movers, undo)]
            new_sj[around] = scaled_jacobians(nodes, tets[around])
        moved_any[movers] |= np.any(nodes[movers] != old, axis=1)
        sj = new_sj
    result = SmoothingResult(
        nodes, int(moved_any.sum()), done, below_before, int(np.sum(sj < threshold)), min_before, float(sj.min())
    )
    log.info(
        "smoothing: %d nodes moved in %d sweeps; elements below %.2f: %d -> %d; min scaled Jacobian %.3f -> %.3f",
        result.moved,
        result.sweeps,
        threshold,
        result.below_before,
        result.below_after,
        result.min_before,
        result.min_after,
    )
    return result


#: :func:`untangle_nodewise` stops when a round reduced the summed shortfall below the threshold by less
#: than this fraction.
MIN_ROUND_GAIN = 0.01
#: The farthest :func:`untangle_nodewise` moves a node, in mean edge lengths of its star.
MAX_UNTANGLE_STEP = 0.5


def untangle_nodewise(model: FEModel, fixed: np.ndarray, *, rounds: int = 10, threshold: float = 1e-3) -> np.ndarray:
    """Last-resort untangling of the few elements left inverted: each free node of an element
    below ``threshold`` in turn goes where its elements fall least below ``threshold`` (summed,
    plus the worst: the count of inverted elements cannot grow by a move that fixes one badly);
    Nelder-Mead from its position, at most ``MAX_UNTANGLE_STEP`` star edges away, Gauss-Seidel
    over the nodes. Returns (N, 3) positions."""
    from scipy.optimize import minimize

    nodes = model.nodes_mm.copy()
    tets = model.tets
    adj = model.node_elements
    previous = np.inf
    for _ in range(rounds):
        sj = scaled_jacobians(nodes, tets)
        shortfall = float(np.maximum(threshold - sj, 0.0).sum())
        if shortfall > (1.0 - MIN_ROUND_GAIN) * previous:  # the last round gained (almost) nothing
            break
        previous = shortfall
        candidates = np.unique(tets[sj < threshold])
        candidates = candidates[~fixed[candidates]]
        if not candidates.size:
            break
        for node in candidates:
            star = adj.of(node)
            corners = nodes[tets[star]]
            slot = tets[star] == node
            scale = float(np.linalg.norm(corners - nodes[node], axis=2).mean())

            def violation(x: np.ndarray) -> float:
                """How far the star's elements fall below ``threshold`` (summed), plus how far
                its worst one does: 0 once all are valid."""
                if np.linalg.norm(x) > MAX_UNTANGLE_STEP:  # stay within the node's star
                    return np.inf
                corners[slot] = nodes[node] + x * scale
                short = np.maximum(threshold - _sj_from_corners(np.transpose(corners, (1, 0, 2))), 0.0)
                return float(short.sum() + short.max())

            before = violation(np.zeros(3))
            found = minimize(
                violation,
                np.zeros(3),
                method="Nelder-Mead",
                options={
                    "xatol": 1e-4,
                    "fatol": 1e-7,
                    "maxiter": 300,
                    "initial_simplex": np.vstack([np.zeros(3), 0.2 * np.eye(3)]),
                },
            )
            if found.fun < before - 1e-9:
                nodes[node] = nodes[node] + found.x * scale
    return nodes


def untangle_patches_nodewise(
    model: FEModel, fixed: np.ndarray, *, rings: int = 2, iterations: int = 30, rounds: int = 10
) -> np.ndarray:
    """:func:`untangle_nodewise`, and where elements stay inverted (a knot of nodes that must move
    together), reset the free nodes within ``rings`` of them by umbrella (Laplacian) smoothing
    with the patch's rim fixed, then untangle again. Returns (N, 3) positions."""
    nodes = untangle_nodewise(model, fixed, rounds=rounds)
    bad = np.flatnonzero(scaled_jacobians(nodes, model.tets) <= 0.0)
    if not bad.size:
        return nodes
    adj = model.node_elements
    patch = model.nodes_within(model.tets[bad], rings)
    free = patch[~fixed[patch]]
    tets_around = adj.of_many(free)
    owner = np.repeat(free, adj.counts()[free])
    for _ in range(iterations):
        corners = nodes[model.tets[tets_around]]  # (P, 4, 3)
        centroid = np.zeros((model.n_nodes, 3))
        np.add.at(centroid, owner, corners.sum(axis=1) - nodes[owner])
        count = np.bincount(owner, minlength=model.n_nodes)[free]
        nodes[free] = centroid[free] / (3.0 * count[:, None])
    log.info("untangling: %d elements left inverted; %d nodes around them reset by smoothing", bad.size, free.size)
    return untangle_nodewise(model.with_nodes(nodes), fixed, rounds=rounds)
