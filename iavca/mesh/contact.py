"""The posed bones as obstacles for the soft tissue: contact for the relaxation and the repair.

A skinned mesh has no contact. Where a joint folds far (the hip and the knee in a squat) the
finishing pass's relaxation (:mod:`iavca.repositioning.relaxation`) lets the belly's skin sink into the
flexed thigh's femur and the tissue behind the knee into its bones, and the repair
(:mod:`iavca.mesh.untangling`) can push a node into a bone while it mends an element. This module
keeps them out: a soft node in contact with a bone stays on the outer side of the plane
tangent to the bone's surface at the bone-surface node nearest to it, a margin away,

    n . x >= n . p + margin,

``p`` that node's position, ``n`` its outward unit normal (the area-weighted normal of the
bone's surface triangles around it). The plane lets the node slide along the bone (contact
without friction); for a convex bone the outer side of a tangent plane holds no bone at all.
Whether a node is in contact is decided by the exact test (a soft node strictly inside a
posed bone element, :class:`iavca.repositioning.pose_quality.BoneInsideTest`); the planes are recomputed as
the nodes slide. The bones are rigid and fixed while the soft tissue moves, so one
:class:`Obstacles` holds for a whole relaxation or repair.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from .metrics import vertex_normals
from .model import FEModel, outer_faces

#: A node in contact is kept this many of its mean edge lengths outside the bone's tangent
#: plane (~1 mm at standard resolution): enough that the exact test no longer finds it inside
#: where the surface curves away.
MARGIN_EDGES = 0.1


class ContactObstacles(Protocol):
    """What the relaxation's contact needs of its obstacles (:class:`Obstacles`, the posed bones;
    :class:`iavca.mesh.selfcontact.SkinContact`, the skin for itself; or both)."""

    def inside(self, nodes_mm: np.ndarray) -> np.ndarray:
        """(K,) sorted: the nodes at ``nodes_mm`` (N, 3) that are inside an obstacle."""
        ...

    def planes(self, nodes_mm: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((K, 3) unit normals, (K,) offsets mm): node ``which[k]`` must keep
        ``normals[k] . x >= offsets[k]``."""
        ...


@dataclass(frozen=True, eq=False)
class Planes:
    """Fixed half-spaces for some nodes: node ``which[k]`` must keep ``normals[k] . x >=
    offsets[k]`` (``which`` (K,), ``normals`` (K, 3) unit, ``offsets`` (K,) mm). The skin of a
    parted fold keeps its contact planes so (:meth:`iavca.mesh.selfcontact.SkinContact.planes`)
    while the optimizer moves it (:func:`iavca.mesh.untangling.untangle_region`)."""

    which: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray


@dataclass(frozen=True, eq=False)
class BoneSurface:
    """The surface of a mesh's bones: ``faces`` (B, 3) node indices of the bone elements'
    outer triangles (outward normals), ``nodes`` (V,) the sorted nodes on them."""

    faces: np.ndarray
    nodes: np.ndarray

    @classmethod
    def of(cls, model: FEModel, node_is_bone: np.ndarray) -> BoneSurface:
        """The surface of the elements of ``model`` whose four nodes are bone (``node_is_bone`` (N,) bool)."""
        bone_tets = model.tets[np.asarray(node_is_bone, bool)[model.tets].all(axis=1)]
        faces = outer_faces(bone_tets, model.n_nodes)
        return cls(faces, np.unique(faces))

    def posed(
        self, nodes_mm: np.ndarray, margin_mm: np.ndarray, inside: Callable[[np.ndarray], np.ndarray]
    ) -> Obstacles:
        """The obstacles for node positions ``nodes_mm`` (N, 3) whose bone nodes stay where
        they are: ``margin_mm`` (N,) each node's margin, ``inside((N, 3)) -> (K,)`` the soft
        nodes to keep out that are inside a bone at the given positions."""
        nodes_mm = np.asarray(nodes_mm, float)
        points = nodes_mm[self.nodes]
        return Obstacles(
            points,
            vertex_normals(nodes_mm, self.faces)[self.nodes],
            cKDTree(points),
            np.asarray(margin_mm, float),
            inside,
        )


@dataclass(frozen=True, eq=False)
class Obstacles:
    """The posed bones of one frame as obstacles (see the module docstring): ``points`` (V, 3)
    mm and ``normals`` (V, 3) outward unit normals of the bone-surface nodes, ``tree`` a
    k-d tree over ``points``, ``margin_mm`` (N,) per node, ``inside`` the exact test
    ((N, 3) positions -> (K,) sorted indices of the soft nodes to keep out found inside)."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    margin_mm: np.ndarray
    inside: Callable[[np.ndarray], np.ndarray]

    def nearest(self, nodes_mm: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((K,) distances mm, (K,) indices into ``points``) of the bone-surface node nearest to
        each node ``which`` (K,) at ``nodes_mm`` (N, 3)."""
        return self.tree.query(np.asarray(nodes_mm, float)[which])

    def planes(
        self, nodes_mm: np.ndarray, which: np.ndarray, nearest: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """((K, 3) unit normals, (K,) offsets mm) of the planes keeping the nodes ``which`` (K,)
        at ``nodes_mm`` (N, 3) out: node ``which[k]`` must satisfy ``normals[k] . x >= offsets[k]``;
        ``nearest`` (K,): their nearest bone-surface nodes (:meth:`nearest`), if known."""
        nearest = self.nearest(nodes_mm, which)[1] if nearest is None else nearest
        normals = self.normals[nearest]
        return normals, np.einsum("ij,ij->i", normals, self.points[nearest]) + self.margin_mm[which]

    def distances_mm(self, nodes_mm: np.ndarray, which: np.ndarray) -> np.ndarray:
        """(K,) distance (mm) from each node ``which`` at ``nodes_mm`` (N, 3) to the nearest bone-surface node."""
        return self.nearest(nodes_mm, which)[0]
