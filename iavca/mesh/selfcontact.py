"""Skin-to-skin contact: the two sides of a fold kept apart in the relaxation.

Where a joint folds far (the thigh on the belly in a squat, the calf on the back of the thigh,
the arm on the flank) skinning lets one side's skin sink into the other's tissue
(:mod:`iavca.mesh.overlap` measures it). This module gives the relaxation
(:mod:`iavca.repositioning.relaxation`) the two sides as obstacles for each other, in the same
form as the bones (:mod:`iavca.mesh.contact`): a skin node ``p`` found inside the body (the exact
test, :func:`iavca.mesh.overlap.points_strictly_inside`) or at a corner of crossing skin
triangles becomes a contact, kept on its side of the plane halfway between it and the opposite
skin,

    n . x_p >= n . (x_p + x_q) / 2 + gap / 2,   n = (n_q - n_p) / |n_q - n_p|,

``q`` the nearest skin node facing it (outward normals ``n_p``, ``n_q`` at least
``FACING_COS`` apart), both at the positions of the alternation before. The opposite node is a
contact too when it lies inside the first side's tissue, so both sides give way by half; where
it does not move, the plane moves on towards it by half the remaining distance each alternation.
The planes let the skin slide (contact without friction). What the planes cannot part (a crease
pinched within a few triangles of itself) :func:`uncross_skin` mends node by node.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np
from scipy.spatial import cKDTree

from .contact import Obstacles
from .metrics import vertex_normals
from .model import Adjacency
from .overlap import crossing_faces, crossing_faces_after, points_strictly_inside
from .relocate import DIRECTIONS, allowed_trials, star_shapes

#: Two skin nodes face each other when their outward normals' cosine is below this: across a
#: fold the sides face each other (cosine ~ -1); neighbours on one side do not (~ +1).
FACING_COS = -0.3
#: The opposite skin node is sought among this many nearest skin nodes.
NEIGHBOURS = 32
#: A contact with no facing skin node nearby gets this offset (mm): its plane never holds it.
UNHELD_MM = -1e12
#: :func:`uncross_skin`'s trial steps, in units of the node's longest skin edge, and its passes.
UNCROSS_STEPS = (0.4, 0.2, 0.1, 0.05)
#: The steps of two corners moved at once where no corner alone parts a pinched pair (each
#: node's 56 trials against the other's: 3,136 a pair of corners).
UNCROSS_PAIR_STEPS = (0.4, 0.2)
#: Two corners are moved at once only where this many pairs or fewer are left (a pinched crease
#: is one or two; dozens are a fold the contact relaxation parts, and would cost ~0.5 s each).
UNCROSS_PAIR_MAX = 4
UNCROSS_ROUNDS = 6

log = logging.getLogger(__name__)


def crossing_corners(nodes_mm: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K,) sorted: the corners of the triangles ``faces`` (F, 3) over ``nodes_mm`` (N, 3)
    that cross another (:func:`iavca.mesh.overlap.crossing_faces`): where two sheets of skin
    cross with no node inside the other's tissue (a thin wedge of a fold), every corner of the
    crossing triangles needs to go to its own side."""
    return np.unique(faces[crossing_faces(nodes_mm, faces)])


@dataclass(frozen=True, eq=False)
class SkinContact:
    """The skin of one zone of a posed body as obstacles for itself (see the module docstring):
    ``faces`` (F, 3) its skin triangles (outward), ``candidates`` (C,) the skin nodes that may
    become contacts, ``tets`` (T, 4) the elements that may hold them, ``gap_mm`` (N,) the gap
    kept per node."""

    faces: np.ndarray
    candidates: np.ndarray
    tets: np.ndarray
    gap_mm: np.ndarray

    @cached_property
    def nodes(self) -> np.ndarray:
        """(S,) sorted: the nodes of :attr:`faces`."""
        return np.unique(self.faces)

    @cached_property
    def local_faces(self) -> np.ndarray:
        """(F, 3) :attr:`faces` as indices into :attr:`nodes`."""
        return np.searchsorted(self.nodes, self.faces)

    def inside(self, nodes_mm: np.ndarray) -> np.ndarray:
        """(K,) sorted: the :attr:`candidates` at ``nodes_mm`` (N, 3) strictly inside one of
        :attr:`tets`, or a corner of one of :attr:`faces` crossing another
        (:func:`crossing_corners`)."""
        x = np.asarray(nodes_mm, float)
        inside = self.candidates[points_strictly_inside(x[self.candidates], x, self.tets)]
        found = np.union1d(inside, crossing_corners(x, self.faces))
        return found[np.isin(found, self.candidates, assume_unique=True)]

    def planes(self, nodes_mm: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((K, 3) unit normals, (K,) offsets mm): node ``which[k]`` at ``nodes_mm`` (N, 3) must
        satisfy ``normals[k] . x >= offsets[k]`` (the halfway plane of the module docstring;
        offset ``UNHELD_MM`` where no skin node faces it)."""
        x = np.asarray(nodes_mm, float)
        which = np.asarray(which, np.int64)
        normals = np.zeros((which.size, 3))
        offsets = np.full(which.size, UNHELD_MM)
        if not which.size:
            return normals, offsets
        skin = self.nodes
        n = np.zeros((len(x), 3))
        n[skin] = vertex_normals(x[skin], self.local_faces)
        k = min(NEIGHBOURS, skin.size)
        _, near = cKDTree(x[skin]).query(x[which], k=k)
        near = skin[np.asarray(near).reshape(which.size, k)]
        facing = np.einsum("kjd,kd->kj", n[near], n[which]) < FACING_COS
        found = facing.any(axis=1)
        q = near[np.arange(which.size), np.argmax(facing, axis=1)][found]
        p = which[found]
        direction = n[q] - n[p]
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        normals[found] = direction
        offsets[found] = np.einsum("kd,kd->k", direction, (x[p] + x[q]) / 2) + self.gap_mm[p] / 2
        return normals, offsets


@dataclass(frozen=True, eq=False)
class SkinAndBones:
    """The skin (:class:`SkinContact`) and the posed bones (:class:`iavca.mesh.contact.Obstacles`)
    as obstacles at once: a fold's tissue must not give way into a bone either. A node is in
    contact if either finds it inside; a skin node (``is_skin`` (N,) bool) is kept on its skin
    plane, any other on its bone plane."""

    skin: SkinContact
    bones: Obstacles
    is_skin: np.ndarray

    def inside(self, nodes_mm: np.ndarray) -> np.ndarray:
        """(K,) sorted: the nodes either obstacle finds inside at ``nodes_mm`` (N, 3)."""
        return np.union1d(self.skin.inside(nodes_mm), self.bones.inside(nodes_mm))

    def planes(self, nodes_mm: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((K, 3) unit normals, (K,) offsets mm) of the nodes ``which`` (K,): each node's
        skin plane or bone plane (see the class docstring)."""
        which = np.asarray(which, np.int64)
        normals, offsets = np.zeros((which.size, 3)), np.zeros(which.size)
        skin = self.is_skin[which]
        for mask, obstacle in ((skin, self.skin), (~skin, self.bones)):
            if mask.any():
                normals[mask], offsets[mask] = obstacle.planes(nodes_mm, which[mask])
        return normals, offsets


@dataclass(frozen=True)
class Uncrossed:
    """Nodes (N, 3) mm after :func:`uncross_skin`; the crossing skin triangle pairs before and
    after, the nodes moved."""

    nodes_mm: np.ndarray
    crossing_before: int
    crossing_after: int
    moved_nodes: int


def uncross_skin(
    nodes_mm: np.ndarray,
    faces: np.ndarray,
    tets: np.ndarray,
    node_elements: Adjacency,
    movable: np.ndarray,
    max_move_mm: np.ndarray,
    *,
    min_altitude_mm: float,
    min_dihedral_deg: float,
    rounds: int = UNCROSS_ROUNDS,
    pairs: np.ndarray | None = None,
) -> Uncrossed:
    """Move the corners of crossing skin triangles, one at a time, to where their triangles
    cross fewer others: what the contact relaxation leaves where a fold's skin is pinched
    within a few elements of itself (the armpit's crease: the two sides of the crossing there
    are 1-4 triangles apart, too close for a plane between them).

    Each corner of a crossing pair (``faces`` (F, 3) the skin triangles over ``nodes_mm`` (N,
    3)) that may move (``movable`` (N,) bool) tries the 26 directions and its normal, both
    ways, at ``UNCROSS_STEPS`` of its longest skin edge, within ``max_move_mm`` (N,) of where it
    started, and takes the trial whose triangles cross the fewest of the triangles near it
    (fewer than now), at an equal count the shortest move, then the one whose star of elements
    (``tets`` (M, 4), ``node_elements`` their adjacency) has the best worst shape, among the trials allowed by
    the needle relocation's rules (:mod:`iavca.mesh.relocate`: no element inverts, none that
    met ``min_altitude_mm`` / ``min_dihedral_deg`` falls below them, no scaled Jacobian below
    0.8 of the smaller of its own and 0.05); ``rounds`` passes. A pass that moves no corner
    tries two corners of each pair at once (``UNCROSS_PAIR_STEPS``, every combination of their
    trials): in a crease pinched to a Z within one or two triangles (the running's armpit) no
    corner alone parts it, two do. ``pairs`` (K, 2): the crossing
    pairs of ``nodes_mm`` if the caller has counted them (:func:`~iavca.mesh.overlap.crossing_faces`)."""
    from .kernels import node_elements as face_map

    x = np.array(nodes_mm, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    indptr, indices = face_map(faces, len(x))
    moves = _CornerMoves(
        x.copy(),
        faces,
        indptr,
        indices,
        tets,
        node_elements,
        np.asarray(max_move_mm, float),
        float(min_altitude_mm),
        float(np.radians(min_dihedral_deg)),
    )
    before = pairs = crossing_faces(x, faces) if pairs is None else pairs
    moved: set[int] = set()
    for _ in range(rounds):
        if not len(pairs):
            break
        start = x.copy()
        centres = x[faces].mean(axis=1)
        tree = cKDTree(centres)
        normals = vertex_normals(x, faces)
        corners = np.unique(faces[pairs])
        for v in corners[movable[corners]]:
            if moves.apply(x, np.array([v]), tree, normals, UNCROSS_STEPS):
                moved.add(int(v))
        if np.array_equal(x, start):  # pinched: no corner alone parts its pair; two at once
            for pair in pairs if len(pairs) <= UNCROSS_PAIR_MAX else ():
                corners = np.unique(faces[pair])
                corners = corners[movable[corners]]
                for v, w in combinations(corners, 2):
                    if moves.apply(x, np.array([v, w]), tree, normals, UNCROSS_PAIR_STEPS):
                        moved.update((int(v), int(w)))
                        break
        if np.array_equal(x, start):
            break
        pairs = crossing_faces_after(x, faces, pairs, np.flatnonzero(np.any(x != start, axis=1)))
    log.info("crossing skin triangles: %d -> %d (%d nodes moved)", len(before), len(pairs), len(moved))
    return Uncrossed(x, len(before), len(pairs), len(moved))


@dataclass(frozen=True, eq=False)
class _CornerMoves:
    """The trial moves of :func:`uncross_skin`: ``origin`` (N, 3) where the nodes started,
    ``faces`` (F, 3) the skin triangles with their node-to-triangle map (``indptr``,
    ``indices``), ``tets`` (M, 4) and ``node_elements`` their adjacency, ``max_move_mm`` (N,)
    how far each node may go from ``origin``, ``a0`` mm / ``d0`` rad the needle bounds."""

    origin: np.ndarray
    faces: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    tets: np.ndarray
    node_elements: Adjacency
    max_move_mm: np.ndarray
    a0: float
    d0: float

    def apply(
        self, x: np.ndarray, nodes: np.ndarray, tree: cKDTree, normals: np.ndarray, steps: tuple[float, ...]
    ) -> bool:
        """Move ``nodes`` (K,) of ``x`` (N, 3, changed in place) together to the trial whose
        triangles cross the fewest of those near them, if fewer than now: each node along
        its normal (``normals`` (N, 3)), against it or one of ``DIRECTIONS`` at ``steps`` of
        its longest skin edge, every combination of the nodes' trials; at an equal count the
        shortest move, then the best worst shape of their elements; among the trials the
        needle relocation's rules allow (the function's docstring). ``tree``: a k-d tree of
        the triangles' centres at ``x``. Whether the nodes moved."""
        from .kernels import count_crossings, count_crossings_moved

        f, ix, ip = self.faces, self.indices, self.indptr
        own = f[np.unique(np.concatenate([ix[ip[v] : ip[v + 1]] for v in nodes]))]
        edges = np.array([np.linalg.norm(x[f[ix[ip[v] : ip[v + 1]]]] - x[v], axis=2).max() for v in nodes])
        reach = 2.0 * edges.max() + float(self.max_move_mm[nodes].max())
        near = f[np.unique(np.concatenate(tree.query_ball_point(x[nodes], reach)).astype(np.int64))]
        # only triangles whose boxes meet the box the moved triangles can reach can cross them
        corners = x[own].reshape(-1, 3)
        farthest = max(steps) * edges.max()
        lo, hi = corners.min(axis=0) - farthest, corners.max(axis=0) + farthest
        near = near[np.all((x[near].max(axis=1) >= lo) & (x[near].min(axis=1) <= hi), axis=1)]
        now = count_crossings(x, own, near)
        if not now:
            return False
        per_node = []
        for v, edge in zip(nodes, edges, strict=True):
            dirs = np.vstack([normals[v], -normals[v], DIRECTIONS])
            trials = (x[v] + edge * np.asarray(steps)[:, None, None] * dirs[None]).reshape(-1, 3)
            per_node.append(trials[np.linalg.norm(trials - self.origin[v], axis=1) <= self.max_move_mm[v]])
        if not all(len(t) for t in per_node):
            return False
        grids = np.meshgrid(*[np.arange(len(t)) for t in per_node], indexing="ij")
        trials = np.stack([t[g.ravel()] for t, g in zip(per_node, grids, strict=True)], axis=1)  # (T, K, 3)
        star = self.tets[np.unique(np.concatenate([self.node_elements.of(v) for v in nodes]))]
        q0, sj0 = star_shapes(x, star, self.a0, self.d0)
        local = np.unique(star)
        pos = np.repeat(x[local][None], len(trials), axis=0)
        pos[:, np.searchsorted(local, nodes)] = trials
        q, sj = star_shapes(pos, np.searchsorted(local, star), self.a0, self.d0)
        allowed = allowed_trials(q, sj, q0, sj0)
        counts = count_crossings_moved(x, own, near, nodes, trials, allowed)
        fewer = np.flatnonzero(allowed & (counts < now))
        if not fewer.size:
            return False
        step = np.round(np.linalg.norm(trials[fewer] - x[nodes], axis=2).sum(axis=1), 9)
        best = fewer[np.lexsort((-q[fewer].min(axis=1), step, counts[fewer]))[0]]
        x[nodes] = trials[best]
        return True
