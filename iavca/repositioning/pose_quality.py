"""Quality of a deformed pose against its rest pose: what the report's Figure 9 judges by eye,
as numbers.

* inverted tets, scaled-Jacobian minimum and 1st percentile, smallest dihedral;
* soft-tissue nodes inside bone (a soft-tissue node strictly inside a deformed bone tet);
* soft-tissue volume change and per-tissue volume change;
* bone rigidity error: the largest distance between a bone node and where its segment's
  rigid transform puts it;
* on request, skin nodes inside the body (the posed body overlapping itself,
  :mod:`iavca.mesh.overlap`).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..io.materials import step_us
from ..mesh.locate import TetLocator, points_in_tets
from ..mesh.metrics import altitudes
from ..mesh.model import FEModel
from ..mesh.overlap import Overlap
from ..mesh.quality import (
    degenerate_elements,
    element_shapes,
    inverted_elements,
    label_volumes,
    min_max_dihedral,
    volumes_and_scaled_jacobians,
)
from ..mesh.topology import present
from ..skeleton.transforms import SegmentTransforms


class BoneInsideTest:
    """Counts soft-tissue nodes inside bone, for many poses of one rest model.

    The bone elements of each segment move rigidly with it, so a soft node lies inside them
    exactly when its position taken back through the segment's rigid transform lies inside
    their rest shape: the rest-shape search structures are built once per segment. Bone
    elements whose nodes belong to different segments (on the embedded avatars ~1,200 at
    standard resolution, in the vertebrae where the spine's segments meet) are tested where
    they are.
    """

    def __init__(self, rest: FEModel, segmentation: Segmentation):
        bone = segmentation.node_is_bone
        self.segments = segmentation.segments
        self.soft_segment = segmentation.node_segment[~bone]
        self.soft = np.flatnonzero(~bone)
        bone_tets = rest.tets[bone[rest.tets].all(axis=1)]
        owner = segmentation.node_segment[bone_tets]
        one = (owner == owner[:, :1]).all(axis=1)
        self.mixed = bone_tets[~one]
        # per segment: the search structure of its bone at rest and a sphere around it (only
        # soft nodes in the sphere are tested)
        self.locators, self.spheres = {}, {}
        for s in np.unique(owner[one, 0]).tolist():
            tets = bone_tets[one & (owner[:, 0] == s)]
            corners = rest.nodes_mm[tets].reshape(-1, 3)
            centre = corners.mean(axis=0)
            self.locators[s] = TetLocator(rest.nodes_mm, tets)
            self.spheres[s] = (centre, float(np.linalg.norm(corners - centre, axis=1).max()) + 1e-3)
        # soft nodes of each segment inside its own bone at rest: they stay so while they move with it
        rest_soft = rest.nodes_mm[self.soft]
        self.own_at_rest = np.zeros(self.soft.size, bool)  # per soft node: inside its own segment's bone at rest
        for s, locator in self.locators.items():
            members = np.flatnonzero(self.soft_segment == s)
            self.own_at_rest[members[locator.contains(rest_soft[members])]] = True

    def count(self, deformed_mm: np.ndarray, transforms: SegmentTransforms, rigid: np.ndarray | None = None) -> int:
        """How many soft nodes of ``deformed_mm`` (N, 3) are strictly inside a bone element, the
        bones posed by ``transforms`` (``rigid`` as :meth:`inside`)."""
        return int(self.inside(deformed_mm, transforms, rigid).size)

    def inside(
        self,
        deformed_mm: np.ndarray,
        transforms: SegmentTransforms,
        rigid: np.ndarray | None = None,
        nodes: np.ndarray | None = None,
    ) -> np.ndarray:
        """(K,) indices of the soft nodes of ``deformed_mm`` (N, 3) strictly inside a bone
        element, the bones posed by ``transforms``, in increasing order.

        :param rigid: (N,) bool, nodes known to move exactly with their own segment's transform
            (:meth:`PoseAssessor.deviations` within ``RIGID_TOL_MM``): they keep their rest relation to that
            segment's bone and are not tested against it.
        :param nodes: (K,) only these nodes are tested (default: every soft node).
        """
        from ..mesh.kernels import within_sphere

        ordered = transforms.reorder(self.segments)
        if nodes is None:
            tested = np.arange(self.soft.size)  # positions in self.soft
        else:
            wanted = np.zeros(len(deformed_mm), bool)
            wanted[nodes] = True
            tested = np.flatnonzero(wanted[self.soft])
        soft = self.soft[tested]
        points = np.ascontiguousarray(deformed_mm[soft], dtype=np.float64)
        segment = self.soft_segment[tested]
        inside = np.zeros(len(points), bool)
        with_own = np.zeros(len(points), bool) if rigid is None else rigid[soft]
        for s, locator in self.locators.items():
            rotation, translation = ordered.rotations[s], ordered.translations_mm[s]
            centre, radius = self.spheres[s]
            near = within_sphere(points, rotation @ centre + translation, radius)
            own = with_own[near] & (segment[near] == s)
            test = near[~own]
            back = (points[test] - translation) @ rotation  # R^T (p - t), as rows
            inside[test] |= locator.contains(back)
        inside |= with_own & self.own_at_rest[tested]  # nodes moving with their segment keep their rest status
        if len(self.mixed):
            inside |= points_in_tets(points, deformed_mm, self.mixed)
        return soft[inside]


@dataclass(frozen=True)
class PoseQuality:
    """Quality figures of one deformed pose (lengths mm, angles deg, volume changes relative)."""

    n_inverted: int
    n_degenerate: int
    scaled_jacobian_min: float
    scaled_jacobian_p1: float
    share_sj_below_threshold: float
    min_dihedral_deg: float
    soft_nodes_inside_bone: int
    soft_volume_change: float
    bone_rigidity_error_mm: float
    label_volume_change: Mapping[str, float]
    #: skin nodes strictly inside another element of the body (:func:`iavca.mesh.overlap.skin_inside_body`,
    #: ~0.3 s at standard resolution), or None where not measured
    skin_nodes_inside_body: int | None = None
    #: pairs of skin triangles that cross each other (:func:`iavca.mesh.overlap.crossing_skin_faces`,
    #: ~0.1 s at standard resolution), or None where not measured
    skin_faces_crossing: int | None = None
    #: where they are: how many per transition region (e.g. ``Hip_R``) or, outside the regions,
    #: per segment (e.g. ``thorax``), most first; None where not measured
    skin_inside_body_where: Mapping[str, int] | None = None
    #: the smallest element altitude (mm; 3 V / largest face area), and how many elements fall
    #: below 0.3 mm (what a posed frame needs for a 0.3 us explicit step at ~1 km/s) and 0.5 mm
    min_altitude_mm: float = float("nan")
    altitudes_below_mm: Mapping[str, int] = field(default_factory=dict)
    #: the explicit time step over the deformable tissues (us; altitude / the material's wave
    #: speed, :mod:`iavca.io.materials`), None where the assessor has no wave speeds
    time_step_us: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)


@dataclass(frozen=True)
class PoseShapes:
    """The element shapes of one pose of a rest model (N nodes, M elements), read-only: each
    node's distance (N,) mm from where its own segment's rigid transform puts it, the elements
    that do not keep their rest shape (K,) indices, and every element's volume (M,) mm^3 and
    scaled Jacobian (M,)."""

    deviation: np.ndarray
    changed: np.ndarray
    volumes_mm3: np.ndarray
    scaled_jacobians: np.ndarray


#: Altitudes (mm) a pose's record counts the elements below: 0.3 mm, what a posed frame needs,
#: and 0.5 mm, what the avatars at rest need, for a 0.3 us explicit step.
POSED_ALTITUDE_BOUNDS_MM = ("0.3", "0.5")
#: A node within this distance (mm) of where its own segment's rigid transform puts it moves
#: with the segment: an element of such nodes of one segment keeps its rest shape.
RIGID_TOL_MM = 1e-9


class PoseAssessor:
    """:class:`PoseQuality` of many poses of one rest model: the rest figures and the bone
    search structures are built once, and only the elements that do not move rigidly with one
    segment (found from the node positions, whatever the deformer) are measured again."""

    @classmethod
    def fit(
        cls,
        rest: FEModel,
        segmentation: Segmentation,
        *,
        sj_threshold: float = 0.2,
        wave_speed_m_s: np.ndarray | None = None,
    ) -> PoseAssessor:
        """The assessor of ``rest`` (its re-segmentation ``segmentation``); elements below
        ``sj_threshold`` count as poor; ``wave_speed_m_s`` (M,): each element's material's
        wave speed, for the explicit time step (:func:`iavca.io.materials.element_wave_speeds`)."""
        return cls(rest, segmentation, sj_threshold=sj_threshold, wave_speed_m_s=wave_speed_m_s)

    def __init__(
        self,
        rest: FEModel,
        segmentation: Segmentation,
        *,
        sj_threshold: float = 0.2,
        wave_speed_m_s: np.ndarray | None = None,
    ):
        self.rest = rest
        self.segmentation = segmentation
        self.sj_threshold = sj_threshold
        self.rest_shapes = element_shapes(rest.nodes_mm, rest.tets)
        self.bone_test = BoneInsideTest(rest, segmentation)
        owner = segmentation.node_segment[rest.tets]
        self.element_segment = np.where((owner == owner[:, :1]).all(axis=1), owner[:, 0], -1)
        self._tets = np.ascontiguousarray(rest.tets, dtype=np.int64)  # the compiled loops' index types
        self._node_segment = np.ascontiguousarray(segmentation.node_segment, dtype=np.int64)
        self.soft_tets = ~segmentation.node_is_bone[rest.tets].all(axis=1)
        self.rest_label_volumes = label_volumes(rest)
        # what an element keeping its rest shape adds to a pose's figures, summed once
        rest_vol = self.rest_shapes.volumes_mm3
        self._rest_soft_mm3 = float(rest_vol[self.soft_tets].sum())
        self._rest_per_label = np.bincount(rest.label_index, weights=rest_vol, minlength=len(rest.label_ids))
        self._dihedral_order = np.argsort(
            self.rest_shapes.min_dihedral, kind="stable"
        )  # the smallest rest angles first
        self._rest_inverted, self._rest_degenerate = self.rest_shapes.inverted, self.rest_shapes.degenerate
        # the altitudes and time steps at rest, in increasing order: a pose measures only the
        # elements that moved and takes the smallest unchanged one from the front of the order
        self._rest_altitude = altitudes(rest.nodes_mm, rest.tets)
        self._altitude_order = np.argsort(self._rest_altitude, kind="stable")
        self._rest_below = {k: int(np.count_nonzero(self._rest_altitude < float(k))) for k in POSED_ALTITUDE_BOUNDS_MM}
        self._wave_speed = None if wave_speed_m_s is None else np.asarray(wave_speed_m_s, float)
        if self._wave_speed is not None:
            self._rest_step_us = step_us(self._rest_altitude, self._wave_speed)
            self._step_order = np.argsort(self._rest_step_us, kind="stable")
        #: a scaled Jacobian that bounds a pose's lowest ones: the rest pose's 2nd percentile
        self._low_sj = float(np.percentile(self.rest_shapes.scaled_jacobians, 2.0)) if len(rest.tets) else 0.0

    def deviations(
        self, deformed_mm: np.ndarray, transforms: SegmentTransforms, nodes: np.ndarray | None = None
    ) -> np.ndarray:
        """(N,) distance (mm, the largest coordinate difference) of each node from where its own
        segment's rigid transform puts it; of the ``nodes`` (K,) indices only, if given."""
        from ..mesh.kernels import rigid_deviations

        seg = self.segmentation
        which = np.arange(self.rest.n_nodes) if nodes is None else np.ascontiguousarray(nodes, dtype=np.int64)
        ordered = transforms.reorder(seg.segments)
        out = np.empty(which.size)
        rigid_deviations(
            np.ascontiguousarray(deformed_mm, dtype=np.float64),
            self.rest.nodes_mm,
            self._node_segment,
            ordered.rotations,
            ordered.translations_mm,
            which,
            out,
        )
        return out

    def shapes(self, deformed_mm: np.ndarray, transforms: SegmentTransforms) -> PoseShapes:
        """The :class:`PoseShapes` of a deformed pose (N, 3): only the elements whose nodes do
        not all move rigidly with one segment are measured; the others keep their rest shape."""
        from ..mesh.kernels import changed_elements

        deviation = self.deviations(deformed_mm, transforms)
        changed = np.empty(len(self.rest.tets), bool)
        changed_elements(self._tets, deviation <= RIGID_TOL_MM, self.element_segment, changed)
        changed = np.flatnonzero(changed)
        return self._measured(
            deformed_mm,
            deviation,
            changed,
            self.rest_shapes.volumes_mm3.copy(),
            self.rest_shapes.scaled_jacobians.copy(),
            changed,
        )

    def moved(
        self, shapes: PoseShapes, nodes_mm: np.ndarray, transforms: SegmentTransforms, moved: np.ndarray
    ) -> PoseShapes:
        """``shapes`` of a pose whose ``moved`` nodes (K,) indices were then moved to
        ``nodes_mm`` (N, 3) (e.g. by the repair): their deviations and their elements' shapes
        measured again."""
        deviation = shapes.deviation.copy()
        deviation[moved] = self.deviations(nodes_mm, transforms, moved)
        around = present(self.rest.node_elements.of_many(moved), len(self.rest.tets))
        changed = np.zeros(len(self.rest.tets), bool)
        changed[shapes.changed] = changed[around] = True
        return self._measured(
            nodes_mm,
            deviation,
            np.flatnonzero(changed),
            shapes.volumes_mm3.copy(),
            shapes.scaled_jacobians.copy(),
            around,
        )

    def _measured(self, nodes_mm, deviation, changed, volumes, sj, measure) -> PoseShapes:
        volumes[measure], sj[measure] = volumes_and_scaled_jacobians(nodes_mm, self.rest.tets, measure)
        for a in (deviation, changed, volumes, sj):
            a.flags.writeable = False
        return PoseShapes(deviation, changed, volumes, sj)

    def scaled_jacobians(self, deformed_mm: np.ndarray, transforms: SegmentTransforms) -> np.ndarray:
        """(M,) scaled Jacobian of every element of the deformed pose."""
        return self.shapes(deformed_mm, transforms).scaled_jacobians

    def assess(
        self,
        deformed_mm: np.ndarray,
        transforms: SegmentTransforms,
        *,
        shapes: PoseShapes | None = None,
        overlap: bool | Overlap = False,
    ) -> PoseQuality:
        """Compare the deformed node positions (N, 3) with the rest pose.

        :param shapes: their :meth:`shapes` (or :meth:`moved`), if known.
        :param overlap: also count the skin nodes inside the body and the skin triangles crossing
            each other (:class:`iavca.mesh.overlap.Overlap`; ~0.2 s at standard resolution), or
            take them from the :class:`~iavca.mesh.overlap.Overlap` given (counted already);
            if False, ``skin_nodes_inside_body`` and ``skin_faces_crossing`` are None.
        """
        bone = self.segmentation.node_is_bone
        shapes = self.shapes(deformed_mm, transforms) if shapes is None else shapes
        deviation, changed, vol, sj = shapes.deviation, shapes.changed, shapes.volumes_mm3, shapes.scaled_jacobians
        rigid = deviation <= RIGID_TOL_MM
        rest = self.rest_shapes
        # the unchanged elements keep their rest volumes and shapes: only the changed ones add a difference
        grown = vol[changed] - rest.volumes_mm3[changed]
        per_label = self._rest_per_label + np.bincount(
            self.rest.label_index[changed], weights=grown, minlength=len(self._rest_per_label)
        )
        b = self.rest_label_volumes
        a = {self.rest.label_name(label): float(v) for label, v in zip(self.rest.label_ids.tolist(), per_label)}
        was_inverted, was_degenerate = self._rest_inverted, self._rest_degenerate
        inverted = int(
            was_inverted.sum() - was_inverted[changed].sum() + inverted_elements(vol[changed], sj[changed]).sum()
        )
        degenerate = int(was_degenerate.sum() - was_degenerate[changed].sum() + degenerate_elements(sj[changed]).sum())
        sj_min, sj_p1 = low_percentiles(sj, [0.0, 1.0], self._low_sj) if sj.size else (np.nan, np.nan)
        if overlap is True:
            overlap = Overlap.of(self.rest, deformed_mm)
        inside = overlap.inside if overlap else None
        crossing = overlap.pairs if overlap else None
        altitude = self._altitudes(deformed_mm, changed)
        return PoseQuality(
            n_inverted=inverted,
            n_degenerate=degenerate,
            scaled_jacobian_min=float(sj_min),
            scaled_jacobian_p1=float(sj_p1),
            share_sj_below_threshold=float(np.count_nonzero(sj < self.sj_threshold) / max(len(sj), 1)),
            min_dihedral_deg=float(np.degrees(self._min_dihedral(deformed_mm, changed, sj)))
            if sj.size
            else float("nan"),
            soft_nodes_inside_bone=self.bone_test.count(deformed_mm, transforms, rigid),
            soft_volume_change=self.soft_volume_change(shapes),
            bone_rigidity_error_mm=float(deviation[bone].max()) if bone.any() else 0.0,
            label_volume_change={k: (a[k] / b[k] - 1.0 if b[k] else 0.0) for k in b},
            skin_nodes_inside_body=None if inside is None else int(inside.size),
            skin_inside_body_where=None if inside is None else self._where(inside),
            skin_faces_crossing=None if crossing is None else len(crossing),
            **altitude,
        )

    def soft_volume_change(self, shapes: PoseShapes) -> float:
        """The soft tissue's volume in a pose of ``shapes`` relative to rest, minus 1 (only the
        changed elements differ from their rest volumes)."""
        changed = shapes.changed
        grown = shapes.volumes_mm3[changed] - self.rest_shapes.volumes_mm3[changed]
        v0 = self._rest_soft_mm3
        return float(grown[self.soft_tets[changed]].sum() / v0) if v0 else 0.0

    def _where(self, nodes: np.ndarray) -> dict[str, int]:
        """{transition region or segment name: how many of ``nodes`` (K,)}, most first: a node
        of a region's band counts for the region, any other for its segment."""
        seg = self.segmentation
        counts = Counter(
            seg.regions[r].name if r >= 0 else seg.segments[s]
            for r, s in zip(seg.node_region[nodes].tolist(), seg.node_segment[nodes].tolist())
        )
        return dict(sorted(counts.items(), key=lambda kc: (-kc[1], kc[0])))

    def _altitudes(self, deformed_mm: np.ndarray, changed: np.ndarray) -> dict:
        """The pose's ``min_altitude_mm``, ``altitudes_below_mm`` and ``time_step_us``: the changed
        elements (K,) measured, the others at their rest altitude."""
        if not len(self._rest_altitude):
            return {}
        is_changed = np.zeros(len(self._rest_altitude), bool)
        is_changed[changed] = True
        new = altitudes(deformed_mm, self._tets, changed)
        rest = self._rest_altitude[changed]
        below = {
            k: n - int(np.count_nonzero(rest < float(k))) + int(np.count_nonzero(new < float(k)))
            for k, n in self._rest_below.items()
        }
        smallest = min(
            _first_unchanged(self._rest_altitude, self._altitude_order, is_changed), float(new.min(initial=np.inf))
        )
        step = None
        if self._wave_speed is not None:
            new_step = step_us(new, self._wave_speed[changed])
            step = min(
                _first_unchanged(self._rest_step_us, self._step_order, is_changed), float(new_step.min(initial=np.inf))
            )
            step = step if np.isfinite(step) else None
        return {"min_altitude_mm": smallest, "altitudes_below_mm": below, "time_step_us": step}

    def _min_dihedral(self, deformed_mm: np.ndarray, changed: np.ndarray, sj: np.ndarray) -> float:
        """The pose's smallest dihedral angle (rad). A tet's scaled Jacobian is at most sqrt(2)
        times the sine of its smallest dihedral angle (at a corner on that edge, the Jacobian
        over the three edge lengths is sin(face angle) sin(face angle) sin(dihedral)), so of
        the changed elements only those with a scaled Jacobian up to sqrt(2) sin(the smallest
        angle elsewhere) can have a smaller one, and only they are measured."""
        is_changed = np.zeros(len(sj), bool)
        is_changed[changed] = True
        head = self._dihedral_order[
            :4096
        ]  # the first unchanged element in the rest order has the smallest unchanged angle
        kept = head[~is_changed[head]]
        if not kept.size:
            kept = self._dihedral_order[~is_changed[self._dihedral_order]]
        best = float(self.rest_shapes.min_dihedral[kept[0]]) if kept.size else np.pi / 2
        candidates = changed[sj[changed] <= np.sqrt(2.0) * np.sin(min(best, np.pi / 2))]
        if candidates.size:
            best = min(best, float(min_max_dihedral(deformed_mm, self._tets, candidates)[0].min()))
        return best


def _first_unchanged(values: np.ndarray, order: np.ndarray, is_changed: np.ndarray) -> float:
    """The smallest of ``values`` (M,) over the elements not ``is_changed`` (M,) bool, found from
    the front of ``order`` (their increasing order): inf if every element changed."""
    head = order[:4096]
    kept = head[~is_changed[head]]
    if not kept.size:
        kept = order[~is_changed[order]]
    return float(values[kept[0]]) if kept.size else float("inf")


def low_percentiles(values: np.ndarray, percents, bound: float) -> np.ndarray:
    """``np.percentile(values, percents)`` (linear interpolation) for low ``percents``, found
    among the values up to ``bound`` only (a sort of a few instead of a partition of all) when
    enough of them lie there to hold the ranks asked for, else over all values."""
    values = np.asarray(values, dtype=np.float64).ravel()
    position = np.asarray(percents, dtype=np.float64) / 100.0 * (values.size - 1)
    lower = np.floor(position).astype(np.int64)
    low = values[values <= bound]
    if low.size < min(int(lower.max()) + 2, values.size) or np.isnan(values).any():
        return np.percentile(values, percents)
    low.sort()
    upper = np.minimum(lower + 1, values.size - 1)
    a, b, t = low[lower], low[upper], position - lower
    return np.where(t >= 0.5, b - (b - a) * (1 - t), a + (b - a) * t)  # numpy's own lerp


def assess_pose(
    rest: FEModel,
    deformed_mm: np.ndarray,
    segmentation: Segmentation,
    transforms: SegmentTransforms,
    *,
    sj_threshold: float = 0.2,
) -> PoseQuality:
    """Compare the deformed node positions (N, 3) of ``rest`` with the rest pose (one pose; use
    a :class:`PoseAssessor` for many)."""
    return PoseAssessor.fit(rest, segmentation, sj_threshold=sj_threshold).assess(deformed_mm, transforms)
