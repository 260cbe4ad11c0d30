"""The finite-element body model: nodes, 4-node tetrahedra, tissue labels, parts, node sets.

:class:`FEModel` is immutable. Its arrays are read-only, its ids are the ids of the source
file (LS-DYNA NID/EID), connectivity is 0-based into the node array, and coordinates are in
millimetres. A deformed pose is ``model.with_nodes(new_xyz_mm)``: a new model sharing the
topology (and the topology caches) of the old one.

The report's MATLAB structures map onto it as follows:

* ``da_tg(i).eln`` (elements of tissue group i) -> ``model.tissue_groups[label]``
* ``da_tg(i).elm`` (nodes of those elements)     -> ``model.tets[model.tissue_groups[label]]``
* ``da_el(i).tgn`` / ``da_el(i).tet``            -> ``model.labels[i]`` / ``model.tets[i]``
* ``da_nd(i).eln`` / ``da_nd(i).xyz``            -> ``model.node_elements.of(i)`` / ``model.nodes_mm[i]``
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from ..errors import ModelError
from .metrics import DEGENERATE_SCALED_JACOBIAN, scaled_jacobians, signed_volumes
from .topology import TET_FACES, present, readonly

log = logging.getLogger(__name__)


def face_counts(tets: np.ndarray, n_nodes: int, faces: np.ndarray = TET_FACES) -> np.ndarray:
    """(4M,) how many of ``tets`` (M, 4) share face ``4 t + f`` (tet ``t``'s corners
    ``faces[f]``): 1 on the boundary, 2 inside a conforming mesh."""
    from .kernels import face_keys, run_lengths

    tets = np.ascontiguousarray(tets, dtype=np.int64)
    n = np.int64(max(n_nodes, 1))
    if n >= 2**21:  # a face's three node indices do not fit one int64 key
        keys = np.sort(tets[:, faces].reshape(-1, 3), axis=1)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        return counts[inverse.ravel()]
    keys = face_keys(tets, n, np.asarray(faces, dtype=np.int64))
    return run_lengths(keys, np.argsort(keys))


def outer_faces(tets: np.ndarray, n_nodes: int, counts: np.ndarray | None = None) -> np.ndarray:
    """(F, 3) int64 the faces of ``tets`` (M, 4) that no other of them shares (their surface),
    outward for positive tets; ``counts``: their :func:`face_counts`, if known."""
    counts = face_counts(tets, n_nodes) if counts is None else counts
    once = np.flatnonzero(counts == 1)
    return np.ascontiguousarray(np.asarray(tets)[(once // 4)[:, None], TET_FACES[once % 4]], dtype=np.int64)


def connected_pieces(tets: np.ndarray, n_nodes: int) -> list[np.ndarray]:
    """Node indices (sorted) of each connected piece of the elements ``tets`` (K, 4): elements
    sharing a node are connected."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not len(tets):
        return []
    rows = np.repeat(tets[:, :1], 3, axis=1).ravel()
    graph = coo_matrix((np.ones(rows.size), (rows, tets[:, 1:].ravel())), shape=(n_nodes, n_nodes))
    _, component = connected_components(graph, directed=False)
    nodes = np.unique(tets)
    return [nodes[component[nodes] == c] for c in np.unique(component[nodes])]


@dataclass(frozen=True)
class Part:
    """An LS-DYNA ``*PART`` card: id, title and the card's integer fields (0 = unset)."""

    id: int
    title: str
    secid: int = 0
    mid: int = 0
    eosid: int = 0
    hgid: int = 0
    grav: int = 0
    adpopt: int = 0
    tmid: int = 0


@dataclass(frozen=True, eq=False)
class NodeSet:
    """A named set of nodes. ``nodes``: (K,) int64 0-based node indices, read-only."""

    id: int
    title: str
    nodes: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "nodes", readonly(self.nodes, np.int64, f"node set {self.id} nodes"))
        if self.nodes.ndim != 1:
            raise ModelError(f"node set {self.id}: `nodes` must be 1-D, got shape {self.nodes.shape}")


@dataclass(frozen=True)
class RawKeyword:
    """A keyword block iavca does not interpret, kept verbatim so that it is written back.

    :param keyword: the keyword as written, e.g. ``"*MAT_ELASTIC"``.
    :param text: the block's exact lines, from the keyword line to the line before the
        next keyword, each ending in a newline.
    :param source: ``"file:line"`` where the block started.
    """

    keyword: str
    text: str
    source: str = ""


@dataclass(frozen=True, eq=False)
class Adjacency:
    """A compressed row map from each node to the elements that use it.

    ``indices[indptr[i]:indptr[i + 1]]`` are the elements of node ``i``.
    """

    indptr: np.ndarray
    indices: np.ndarray

    def of(self, node: int) -> np.ndarray:
        """Element indices using ``node`` (0-based), ascending."""
        return self.indices[self.indptr[node] : self.indptr[node + 1]]

    def counts(self) -> np.ndarray:
        """(N,) number of elements around each node."""
        return np.diff(self.indptr)

    def of_many(self, nodes: np.ndarray) -> np.ndarray:
        """The element indices of each of ``nodes`` in turn, concatenated (node order kept)."""
        nodes = np.asarray(nodes, np.int64)
        counts = self.indptr[nodes + 1] - self.indptr[nodes]
        offsets = np.repeat(self.indptr[nodes] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        return self.indices[np.arange(int(counts.sum())) + offsets]


#: cached_property names that depend on topology only; with_nodes() carries them over.
_TOPOLOGY_CACHES = (
    "node_elements",
    "face_counts",
    "boundary_faces",
    "boundary_nodes",
    "on_boundary",
    "label_ids",
    "label_index",
    "tissue_groups",
    "tissue_nodes",
)


@dataclass(frozen=True, eq=False)
class FEModel:
    """A labelled tetrahedral finite-element model.

    :param node_ids: (N,) int64 node ids as in the source file, unique.
    :param nodes_mm: (N, 3) float64 node coordinates in millimetres.
    :param element_ids: (M,) int64 element ids as in the source file, unique.
    :param tets: (M, 4) int64 0-based node indices of each tetrahedron.
    :param labels: (M,) int32 tissue label of each element (the LS-DYNA part id).
    :param label_names: label -> tissue name.
    :param parts: label -> :class:`Part` card data (LS-DYNA), where known.
    :param node_sets: named node sets.
    :param title: model title (``*TITLE``).
    :param keywords: uninterpreted keyword blocks, kept verbatim.
    :param source: the file the model was read from, if any (writers refuse to overwrite it).

    All arrays are stored read-only. Construction validates ids, connectivity and
    coordinates and raises :class:`~iavca.errors.ModelError` with counts and examples.
    """

    node_ids: np.ndarray
    nodes_mm: np.ndarray
    element_ids: np.ndarray
    tets: np.ndarray
    labels: np.ndarray
    label_names: Mapping[int, str] = field(default_factory=dict)
    parts: Mapping[int, Part] = field(default_factory=dict)
    node_sets: tuple[NodeSet, ...] = ()
    title: str = ""
    keywords: tuple[RawKeyword, ...] = ()
    source: str | None = None

    # ------------------------------------------------------------------ construction
    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        put("nodes_mm", readonly(self.nodes_mm, np.float64, "nodes_mm"))
        put("node_ids", readonly(self.node_ids, np.int64, "node_ids"))
        put("tets", readonly(self.tets, np.int64, "tets"))
        put("element_ids", readonly(self.element_ids, np.int64, "element_ids"))
        put("labels", readonly(self.labels, np.int32, "labels"))
        put("label_names", MappingProxyType({int(k): str(v) for k, v in dict(self.label_names).items()}))
        put("parts", MappingProxyType({int(k): v for k, v in dict(self.parts).items()}))
        put("node_sets", tuple(self.node_sets))
        put("keywords", tuple(self.keywords))
        self._check_shapes()
        self._check_ids()
        self._check_connectivity()
        self._check_coordinates(self.nodes_mm)
        n_bad = int(np.count_nonzero(self.degenerate_elements))
        if n_bad:
            first = int(self.element_ids[np.flatnonzero(self.degenerate_elements)[0]])
            log.warning("%d degenerate (zero-volume) tetrahedra, first element id %d", n_bad, first)

    @classmethod
    def from_arrays(
        cls,
        nodes_mm: np.ndarray,
        tets: np.ndarray,
        labels: np.ndarray | None = None,
        *,
        node_ids: np.ndarray | None = None,
        element_ids: np.ndarray | None = None,
        label_names: Mapping[int, str] | None = None,
        **kwargs: object,
    ) -> FEModel:
        """Build a model from arrays, numbering nodes and elements 1..N and 1..M by default.

        :param nodes_mm: (N, 3) coordinates in mm.
        :param tets: (M, 4) 0-based connectivity.
        :param labels: (M,) tissue labels (default: all 1).
        """
        nodes_mm = np.asarray(nodes_mm)
        tets = np.asarray(tets)
        n = nodes_mm.shape[0] if nodes_mm.ndim else 0
        m = tets.shape[0] if tets.ndim else 0
        return cls(
            node_ids=np.arange(1, n + 1) if node_ids is None else node_ids,
            nodes_mm=nodes_mm,
            element_ids=np.arange(1, m + 1) if element_ids is None else element_ids,
            tets=tets,
            labels=np.ones(m, np.int32) if labels is None else labels,
            label_names={} if label_names is None else label_names,
            **kwargs,  # type: ignore[arg-type]
        )

    def _check_shapes(self) -> None:
        n, m = self.node_ids.shape[0], self.tets.shape[0] if self.tets.ndim == 2 else -1
        problems = []
        if self.nodes_mm.ndim != 2 or self.nodes_mm.shape[1] != 3:
            problems.append(f"`nodes_mm` must have shape (N, 3), got {self.nodes_mm.shape}")
        elif self.nodes_mm.shape[0] != n:
            problems.append(f"len(node_ids) = {n}, but len(nodes_mm) = {self.nodes_mm.shape[0]}")
        if self.node_ids.ndim != 1:
            problems.append(f"`node_ids` must be 1-D, got shape {self.node_ids.shape}")
        if self.tets.ndim != 2 or self.tets.shape[1] != 4:
            problems.append(f"`tets` must have shape (M, 4), got {self.tets.shape}")
        else:
            if self.element_ids.shape != (m,):
                problems.append(f"len(tets) = {m}, but element_ids has shape {self.element_ids.shape}")
            if self.labels.shape != (m,):
                problems.append(f"len(tets) = {m}, but labels has shape {self.labels.shape}")
        if problems:
            raise ModelError("; ".join(problems))

    @staticmethod
    def _first_duplicate(ids: np.ndarray) -> tuple[int, int]:
        """(number of repeated entries, first repeated id) of a 1-D id array."""
        order = np.argsort(ids, kind="stable")
        s = ids[order]
        dup = np.flatnonzero(s[1:] == s[:-1])
        return (len(dup), int(s[dup[0]])) if len(dup) else (0, 0)

    def _check_ids(self) -> None:
        for what, ids in (("node", self.node_ids), ("element", self.element_ids)):
            count, first = self._first_duplicate(ids)
            if count:
                where = np.flatnonzero(ids == first)[:2].tolist()
                raise ModelError(
                    f"{count} duplicate {what} ids; first: id {first} at indices {where[0]} and {where[1]}"
                )

    def _check_connectivity(self) -> None:
        n = self.node_ids.shape[0]
        bad = (self.tets < 0) | (self.tets >= n)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            r = rows[0]
            raise ModelError(
                f"{len(rows)} elements reference nodes outside 0..{n - 1}; first: element id "
                f"{int(self.element_ids[r])} has connectivity {self.tets[r].tolist()}"
            )
        for ns in self.node_sets:
            if ns.nodes.size and (ns.nodes.min() < 0 or ns.nodes.max() >= n):
                raise ModelError(f"node set {ns.id} ({ns.title!r}) has node indices outside 0..{n - 1}")

    def _check_coordinates(self, xyz: np.ndarray) -> None:
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.all():
            rows = np.flatnonzero(~finite)
            raise ModelError(
                f"{len(rows)} nodes have NaN or infinite coordinates; first: node id "
                f"{int(self.node_ids[rows[0]])} at {xyz[rows[0]].tolist()}"
            )

    # ------------------------------------------------------------------ copies
    def with_nodes(self, nodes_mm: np.ndarray) -> FEModel:
        """A copy with new (N, 3) coordinates in mm, sharing topology and topology caches."""
        xyz = readonly(nodes_mm, np.float64, "nodes_mm")
        if xyz.shape != self.nodes_mm.shape:
            raise ModelError(f"`nodes_mm` must have shape {self.nodes_mm.shape}, got {xyz.shape}")
        self._check_coordinates(xyz)
        new = object.__new__(FEModel)
        for f in dataclasses.fields(self):
            object.__setattr__(new, f.name, getattr(self, f.name))
        object.__setattr__(new, "nodes_mm", xyz)
        object.__setattr__(new, "source", None)
        for name in _TOPOLOGY_CACHES:
            if name in self.__dict__:
                new.__dict__[name] = self.__dict__[name]
        return new

    def with_labels(
        self, labels: np.ndarray, label_names: Mapping[int, str], parts: Mapping[int, Part] | None = None
    ) -> FEModel:
        """A copy whose elements carry other labels (e.g. the 53 repositioning parts)."""
        return dataclasses.replace(self, labels=labels, label_names=label_names, parts=parts or {}, source=None)

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self) -> int:
        return int(self.node_ids.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.tets.shape[0])

    def label_name(self, label: int) -> str:
        """The tissue name of ``label`` (``"label_<n>"`` when the table has none)."""
        return self.label_names.get(int(label), f"label_{int(label)}")

    def __repr__(self) -> str:
        return (
            f"FEModel({self.n_nodes} nodes, {self.n_elements} tets, {len(self.label_ids)} labels"
            + (f", title={self.title!r}" if self.title else "")
            + ")"
        )

    # ------------------------------------------------------------------ geometry caches
    @cached_property
    def volumes_mm3(self) -> np.ndarray:
        """(M,) signed volume of each tet in mm^3 (negative = inverted)."""
        v = signed_volumes(self.nodes_mm, self.tets)
        v.flags.writeable = False
        return v

    @cached_property
    def degenerate_elements(self) -> np.ndarray:
        """(M,) bool: tets whose absolute scaled Jacobian is below 1e-9 (zero volume)."""
        out = np.abs(scaled_jacobians(self.nodes_mm, self.tets)) < DEGENERATE_SCALED_JACOBIAN
        out.flags.writeable = False
        return out

    # ------------------------------------------------------------------ topology caches
    @cached_property
    def node_elements(self) -> Adjacency:
        """Node -> element adjacency (the report's ``da_nd(i).eln``)."""
        from .kernels import node_elements

        indptr, indices = node_elements(np.ascontiguousarray(self.tets, dtype=np.int64), self.n_nodes)
        indices.flags.writeable = False
        indptr.flags.writeable = False
        return Adjacency(indptr, indices)

    @cached_property
    def face_counts(self) -> np.ndarray:
        """(4M,) how many tets share face ``4 t + f`` (tet ``t``'s face ``TET_FACES[f]``)."""
        return face_counts(self.tets, self.n_nodes)

    @cached_property
    def boundary_faces(self) -> np.ndarray:
        """(K, 3) int64 boundary (skin) triangles, 0-based, outward normals for positive tets."""
        count = self.face_counts
        if np.any(count > 2):
            log.warning("%d faces are shared by more than two tetrahedra (non-manifold mesh)", int(np.sum(count > 2)))
        out = outer_faces(self.tets, self.n_nodes, count)
        out.flags.writeable = False
        return out

    def nodes_within(self, nodes: np.ndarray, rings: int) -> np.ndarray:
        """(K,) sorted indices of ``nodes`` (any shape of node indices) and of every node within
        ``rings`` element rings of them (one ring: the nodes of the elements using them)."""
        out = present(nodes, self.n_nodes)
        for _ in range(rings):
            out = present(self.tets[self.node_elements.of_many(out)], self.n_nodes)
        return out

    @cached_property
    def boundary_nodes(self) -> np.ndarray:
        """(K,) int64 sorted indices of the nodes on the boundary (skin)."""
        out = np.unique(self.boundary_faces)
        out.flags.writeable = False
        return out

    @cached_property
    def on_boundary(self) -> np.ndarray:
        """(N,) bool, read-only: whether each node is on the boundary (skin): :attr:`boundary_nodes`
        as a mask."""
        out = np.zeros(self.n_nodes, bool)
        out[self.boundary_nodes] = True
        out.flags.writeable = False
        return out

    @cached_property
    def label_ids(self) -> np.ndarray:
        """Sorted labels present on at least one element."""
        out = np.unique(self.labels)
        out.flags.writeable = False
        return out

    @cached_property
    def label_index(self) -> np.ndarray:
        """(M,) int64 position of each element's label in :attr:`label_ids`."""
        out = np.searchsorted(self.label_ids, self.labels).astype(np.int64)
        out.flags.writeable = False
        return out

    @cached_property
    def tissue_groups(self) -> Mapping[int, np.ndarray]:
        """label -> (k,) element indices of that tissue (the report's ``da_tg(i).eln``)."""
        order = np.argsort(self.labels, kind="stable")
        bounds = np.searchsorted(self.labels[order], self.label_ids)
        groups = {}
        for label, chunk in zip(self.label_ids.tolist(), np.split(order, bounds[1:])):
            chunk = chunk.astype(np.int64)
            chunk.flags.writeable = False
            groups[int(label)] = chunk
        return MappingProxyType(groups)

    @cached_property
    def tissue_nodes(self) -> Mapping[int, np.ndarray]:
        """label -> sorted node indices used by that tissue's elements (shared nodes appear in several)."""
        out = {}
        for label, elems in self.tissue_groups.items():
            nodes = np.unique(self.tets[elems])
            nodes.flags.writeable = False
            out[label] = nodes
        return MappingProxyType(out)

    def node_index(self, node_ids: np.ndarray) -> np.ndarray:
        """0-based indices of the given node ids; raises ModelError naming unknown ids."""
        ids = np.asarray(node_ids, dtype=np.int64)
        order = np.argsort(self.node_ids)
        pos = np.searchsorted(self.node_ids, ids, sorter=order)
        pos = np.clip(pos, 0, max(self.n_nodes - 1, 0))
        found = order[pos] if self.n_nodes else pos
        ok = self.n_nodes > 0 and (self.node_ids[found] == ids)
        if not np.all(ok):
            missing = ids[~np.asarray(ok, bool)] if self.n_nodes else ids
            raise ModelError(f"{missing.size} unknown node ids; first: {int(missing.ravel()[0])}")
        return found
