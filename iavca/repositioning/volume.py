"""Soft-tissue volume restored after skinning: the skin around a flexed joint bulges out by
the volume the joint's transition region lost.

Skinning blends rigid motions, so the tissue on the inside of a flexed joint is compressed and
loses volume that real tissue (nearly incompressible) would push outwards: at deep hip flexion
each hip band loses 16-17 % of its volume. Following Rohmer, Hahmann and Cani ("Exact volume
preserving skinning with shape control", ACM SIGGRAPH/Eurographics Symposium on Computer
Animation 2009), a geometric step after the skinning gives the volume back: the skin is offset
along its normals by an amount that falls off with the distance from the joint's crease, and
the offset's size is the one that restores the lost volume exactly (the volume of a tet mesh
whose nodes move by ``s u`` is a cubic in ``s``).

Per transition region (:class:`~iavca.anatomy.segmentation.TransitionRegion`) a :class:`Zone` is fitted
once: the skin nodes within ``SKIN_REACH`` falloffs of the region's mid-band skin (where its
two segments' weights are nearest equal), their profile ``exp(-(d / FALLOFF_MM)^2)``, and the
soft-tissue nodes inside the skin within ``DEPTH_REACH`` falloffs, into which the skin's
offset spreads by ``DIFFUSION_SWEEPS`` sweeps of neighbour averaging (a smooth field that
fades towards the bones, which never move, and the zone's edge). A frame then costs a few
sparse products and volume sums per region whose volume changed.

It is a finishing step of the quality gate, so it must not undo the gate: nodes of elements
below ``HOLD_SJ`` hold still, the skin's offset fades to nothing within ``TAPER_MM`` of them,
and no element may end below ``min(GUARD_SJ, half its scaled Jacobian before)`` if it got
worse: the elements that would are held too and the offset found again (``MAX_ROUNDS``), then,
if some still would, the offset is halved until none does. Nothing is ever inverted by it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..anatomy.segmentation import Segmentation
from ..mesh.metrics import vertex_normals
from ..mesh.model import FEModel
from ..mesh.quality import volumes_and_scaled_jacobians
from ..mesh.topology import readonly

log = logging.getLogger(__name__)

#: The skin's offset profile falls off as exp(-(d / FALLOFF_MM)^2) with the distance d (mm)
#: from the region's mid-band skin.
FALLOFF_MM = 100.0
#: Skin nodes within this many falloffs move; soft-tissue nodes within DEPTH_REACH follow.
SKIN_REACH = 2.0
DEPTH_REACH = 3.0
#: Sweeps of neighbour averaging that carry the skin's offset into the tissue below it.
DIFFUSION_SWEEPS = 20
#: A region's mid-band: its skin nodes whose blend, 2 (1 - sum of squared skinning weights)
#: (1 where two segments weigh the same, 0 on one segment), exceeds this.
MID_BAND = 0.5
#: Nodes of elements below this scaled Jacobian hold still, and the skin's offset fades to
#: nothing within TAPER_MM of any held node.
HOLD_SJ = 0.05
TAPER_MM = 30.0
#: No element that got worse may end below min(GUARD_SJ, half its scaled Jacobian before).
GUARD_SJ = 0.1
#: Times the offending elements are held and the offset found again before it is halved.
MAX_ROUNDS = 6
#: No skin node moves farther than this (mm), whatever the volume asks.
MAX_OFFSET_MM = 20.0
#: A region whose volume changed by less than this share of its rest volume is left as it is.
MIN_CHANGE = 0.002


@dataclass(frozen=True, eq=False)
class Zone:
    """What one transition region moves to restore its volume (fitted once per avatar).

    :param elements: (E,) the region's soft-tissue elements: their rest volume is the target.
    :param nodes: (Z,) the zone's nodes, skin first (``n_skin`` of them), then the tissue below.
    :param profile: (n_skin,) the skin's offset per unit offset size, in (0, 1].
    :param neighbours: (Z - n_skin, Z) 0/1 adjacency of the tissue nodes within the zone, and
        ``degree`` (Z - n_skin,) their neighbour counts in the whole mesh (a neighbour outside
        the zone counts with offset 0).
    :param touched: (T,) the elements with a node in the zone.
    """

    name: str
    elements: np.ndarray
    rest_mm3: float
    nodes: np.ndarray
    n_skin: int
    profile: np.ndarray
    neighbours: sp.csr_matrix
    degree: np.ndarray
    touched: np.ndarray  # (T,) the elements with a node in the zone: the only ones it changes


@dataclass(frozen=True)
class ZoneChange:
    """What one region's restoration did: its volume change before and after (mm^3, negative:
    lost), the offset size (mm: the largest skin move; negative: inwards) and the nodes held."""

    name: str
    before_mm3: float
    after_mm3: float
    offset_mm: float
    held: int


@dataclass(frozen=True)
class Restored:
    """Positions (N, 3) mm after the restoration and what each region did."""

    nodes_mm: np.ndarray
    zones: tuple[ZoneChange, ...]


def _edges(model: FEModel) -> sp.csr_matrix:
    """(N, N) 0/1 matrix of the mesh's edges (:func:`iavca.mesh.kernels.node_neighbours`)."""
    from ..mesh.kernels import node_neighbours

    adjacency = model.node_elements
    indptr, neighbours = node_neighbours(
        np.ascontiguousarray(model.tets, dtype=np.int64), adjacency.indptr, adjacency.indices
    )
    return sp.csr_matrix((np.ones(neighbours.size), neighbours, indptr), shape=(model.n_nodes, model.n_nodes))


def fit_zones(model: FEModel, segmentation: Segmentation, element_region: np.ndarray) -> tuple[Zone, ...]:
    """The :class:`Zone` of each transition region that has a mid-band on the skin.

    :param element_region: (M,) the transition region each element lies in, or -1
        (:attr:`iavca.anatomy.parts.Parts.element_region`).
    """
    bone = segmentation.node_is_bone
    skin = model.on_boundary & ~bone
    soft_element = ~bone[model.tets].all(axis=1)
    _, weights = segmentation.skinning_weights(model.nodes_mm)
    blend = np.clip(2.0 * (1.0 - (weights**2).sum(axis=1)), 0.0, 1.0)
    edges = _edges(model)
    degree = np.diff(edges.indptr)
    skin_nodes = np.flatnonzero(skin)
    zones = []
    for k, region in enumerate(segmentation.regions):
        elements = np.flatnonzero((element_region == k) & soft_element)
        members = np.flatnonzero(segmentation.node_region == k)
        mid = members[skin[members] & (blend[members] > MID_BAND)]
        if not (elements.size and mid.size):
            continue
        reach = DEPTH_REACH * FALLOFF_MM
        centres = model.nodes_mm[mid]
        near = np.flatnonzero(
            np.all(
                (model.nodes_mm > centres.min(axis=0) - reach) & (model.nodes_mm < centres.max(axis=0) + reach), axis=1
            )
        )
        distance = np.full(model.n_nodes, np.inf)
        distance[near] = cKDTree(centres).query(model.nodes_mm[near], distance_upper_bound=reach)[0]
        moving_skin = skin_nodes[distance[skin_nodes] < SKIN_REACH * FALLOFF_MM]
        below = np.flatnonzero((distance < reach) & ~skin & ~bone)
        nodes = np.concatenate([moving_skin, below])
        local = edges[below][:, nodes].tocsr()
        touched = np.zeros(len(model.tets), bool)
        touched[model.node_elements.of_many(nodes)] = True
        zones.append(
            Zone(
                region.name,
                readonly(elements),
                float(model.volumes_mm3[elements].sum()),
                readonly(nodes),
                int(moving_skin.size),
                readonly(np.exp(-((distance[moving_skin] / FALLOFF_MM) ** 2))),
                local,
                readonly(degree[below]),
                readonly(np.flatnonzero(touched)),
            )
        )
    return tuple(zones)


class VolumeRestorer:
    """Restores the soft-tissue volume of each transition region of one avatar's frames.

    :param model: the avatar at rest; ``segmentation`` and ``element_region`` (M,) its
        re-segmentation (:class:`iavca.anatomy.parts.Parts`).
    """

    @classmethod
    def fit(cls, model: FEModel, segmentation: Segmentation, element_region: np.ndarray) -> VolumeRestorer:
        """The restorer of ``model`` at rest: its transition regions' zones (:func:`fit_zones`)."""
        return cls(model, segmentation, element_region)

    def __init__(self, model: FEModel, segmentation: Segmentation, element_region: np.ndarray):
        self.tets = model.tets
        self.faces = model.boundary_faces
        self.bone = segmentation.node_is_bone
        self.zones = fit_zones(model, segmentation, element_region)

    def restore(self, nodes_mm: np.ndarray, sj: np.ndarray, hold: np.ndarray | None = None) -> Restored:
        """Positions (N, 3) mm of a frame (after the repair) with each region's volume restored.

        :param sj: (M,) the frame's scaled Jacobians (the guard's reference).
        :param hold: (K,) indices of more nodes to hold still (the skin's offset fades around
            them as around the nodes of poor elements).
        """
        out = np.array(nodes_mm, dtype=np.float64)
        sj = np.asarray(sj, dtype=np.float64)  # the guard compares with these, whatever earlier regions did
        normals = vertex_normals(out, self.faces)
        held = self.bone.copy()
        held[self.tets[sj < HOLD_SJ]] = True
        if hold is not None:
            held[hold] = True
        changes = []
        for zone in self.zones:
            volume = float(volumes_and_scaled_jacobians(out, self.tets, zone.elements)[0].sum())
            loss = zone.rest_mm3 - volume
            if abs(loss) < MIN_CHANGE * zone.rest_mm3:
                continue
            offset, zone_held = self._restore_zone(zone, out, normals, sj, held, loss)
            out[zone.nodes] += offset
            size = float(np.linalg.norm(offset[: zone.n_skin], axis=1).max(initial=0.0)) * (1.0 if loss > 0 else -1.0)
            after = float(volumes_and_scaled_jacobians(out, self.tets, zone.elements)[0].sum())
            changes.append(ZoneChange(zone.name, -loss, after - zone.rest_mm3, size, zone_held))
            log.debug(
                "volume %s: %+.3f L -> %+.3f L, skin offset %+.1f mm, %d nodes held",
                zone.name,
                -loss / 1e6,
                (after - zone.rest_mm3) / 1e6,
                size,
                zone_held,
            )
        return Restored(out, tuple(changes))

    def _field(self, zone: Zone, normals: np.ndarray, positions: np.ndarray, held: np.ndarray) -> np.ndarray:
        """(Z, 3) the zone's offset per unit size: the skin's profile along its normals, faded
        near held nodes, spread into the tissue below (held nodes keep 0)."""
        u = np.zeros((zone.nodes.size, 3))
        skin = zone.nodes[: zone.n_skin]
        taper = np.ones(zone.n_skin)
        holding = np.flatnonzero(held[zone.nodes] & ~self.bone[zone.nodes])
        if holding.size:
            distance, _ = cKDTree(positions[zone.nodes[holding]]).query(positions[skin], distance_upper_bound=TAPER_MM)
            taper = np.clip(distance / TAPER_MM, 0.0, 1.0) ** 2
        u[: zone.n_skin] = (zone.profile * taper)[:, None] * normals[skin]
        free = ~held[zone.nodes[zone.n_skin :]]
        rows, degree = zone.neighbours[free], zone.degree[free][:, None]
        index = zone.n_skin + np.flatnonzero(free)
        for _ in range(DIFFUSION_SWEEPS):
            u[index] = (rows @ u) / degree
        return u

    def _restore_zone(
        self, zone: Zone, positions: np.ndarray, normals: np.ndarray, sj: np.ndarray, held: np.ndarray, loss: float
    ) -> tuple[np.ndarray, int]:
        """((Z, 3) the zone's offset, how many of its soft nodes were held) restoring ``loss``
        mm^3 (negative: a gain to take back)."""
        held = held.copy()
        for _ in range(MAX_ROUNDS):
            u = self._field(zone, normals, positions, held)
            if not np.any(u):
                return u, int((held & ~self.bone)[zone.nodes].sum())
            size = self._size(positions, zone.nodes, u, zone.touched, loss)
            bad = self._worse(positions, zone.nodes, size * u, zone.touched, sj)
            if not bad.size:
                break
            held[self.tets[bad]] = True
        halvings = 0
        while bad.size and halvings < 12:
            size, halvings = 0.5 * size, halvings + 1
            bad = self._worse(positions, zone.nodes, size * u, zone.touched, sj)
        if bad.size:
            size = 0.0
        return size * u, int((held & ~self.bone)[zone.nodes].sum())

    def _size(self, positions, nodes, u, touched, loss) -> float:
        """The offset size s (mm) whose volume gain over ``touched`` is ``loss``: the volume is
        a cubic in s, found exactly from five samples; the root nearest 0, within the bound."""
        samples = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * (MAX_OFFSET_MM / 4.0)
        trial = positions.copy()
        volumes = []
        for s in samples:
            trial[nodes] = positions[nodes] + s * u
            volumes.append(volumes_and_scaled_jacobians(trial, self.tets, touched)[0].sum())
        cubic = np.polyfit(samples / MAX_OFFSET_MM, np.array(volumes) - volumes[2] - loss, 3)
        roots = np.roots(cubic) * MAX_OFFSET_MM
        real = roots[np.abs(roots.imag) < 1e-9].real
        real = real[np.abs(real) <= MAX_OFFSET_MM]
        if real.size:
            return float(real[np.argmin(np.abs(real))])
        return MAX_OFFSET_MM if loss > 0 else -MAX_OFFSET_MM  # more is asked than the bound allows

    def _worse(self, positions, nodes, offset, touched, sj) -> np.ndarray:
        """Elements of ``touched`` the offset would leave below min(GUARD_SJ, half their scaled
        Jacobian) and worse than they were."""
        trial = positions.copy()
        trial[nodes] += offset
        after = volumes_and_scaled_jacobians(trial, self.tets, touched)[1]
        before = sj[touched]
        return touched[(after < before) & (after < np.minimum(GUARD_SJ, 0.5 * before))]
