"""The quality gate: the steps that take a deformed frame to one that meets the targets.

Every frame's inverted elements are repaired (:meth:`Gate.repair`: soft-tissue nodes move,
bones and then skin fixed, :func:`iavca.repositioning.repair.repair_frame`). A single pose then
gets the finishing pass (:meth:`Gate.finish`), each step a function ``Frame -> StepResult``:

1. :meth:`Gate.relax`: the soft tissue's interior relaxed as rigidly as possible
   (:mod:`iavca.repositioning.relaxation`) with the posed bones as obstacles
   (:mod:`iavca.mesh.contact`), what that inverted repaired; tried again holding the nodes a
   try pushed into bone, then with the skin held; kept only if it leaves fewer poor elements;
2. :meth:`Gate.optimize`: the elements below scaled Jacobian 0.2 optimized by the repair's
   solver (:func:`iavca.repositioning.repair.optimize_frame`);
3. :meth:`Gate.restore_volume`: the soft-tissue volume each transition region lost given back
   as a skin bulge (:mod:`iavca.repositioning.volume`);
4. :meth:`Gate.smooth`: node-by-node smoothing of what is still poor
   (:func:`iavca.repositioning.repair.improve_frame`).

Steps 2-4 run through :meth:`Gate.holding_pushed`: a step that pushes soft nodes into bone
keeps its result with them put back, or runs again holding them.

Then every pose (a motion's frame when asked) gets :meth:`Gate.separate_skin`, the skin kept
out of the body where a fold makes it overlap itself (:mod:`iavca.mesh.selfcontact`), and every
frame :meth:`Gate.lift_needles`. Bone nodes never move. The bounds are a
:class:`~iavca.repositioning.settings.GateSettings`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from ..anatomy.parts import Parts
from ..mesh.contact import MARGIN_EDGES, BoneSurface, Obstacles, Planes
from ..mesh.metrics import needle_elements
from ..mesh.model import FEModel
from ..mesh.overlap import Overlap
from ..mesh.quality import scaled_jacobians
from ..mesh.relocate import relocate_needles
from ..mesh.selfcontact import SkinAndBones, SkinContact, uncross_skin
from ..mesh.smoothing import mean_edge_lengths
from ..mesh.topology import present
from .frame import Frame, Laps, StepResult
from .pose_quality import RIGID_TOL_MM, PoseAssessor
from .relaxation import MAX_CONTACTS, InteriorRelaxer
from .repair import improve_frame, optimize_frame, repair_frame, repair_thresholds, smoothing_interfaces
from .settings import GateSettings
from .targets import quality_targets
from .volume import VolumeRestorer

log = logging.getLogger(__name__)

#: A skin contact round is kept when it leaves the share of elements below the assessor's
#: threshold and the soft-tissue volume change within their targets (``targets.toml``), or
#: within this slack of what they were: parting a fold squeezes its tissue (the Figure 9 bar at
#: 150 deg, its joint 10 mm off the inner side: 99 skin nodes overlapping -> 0, the share below
#: 0.2 4.95 -> 3.26 %, the soft volume +6.57 -> +6.68 %).
SHARE_BELOW_SLACK, SOFT_VOLUME_SLACK = 0.001, 0.005
#: The skin contact's obstacles reach this much beyond its zone of free nodes: a free skin node
#: may end up in the elements next to it.
ZONE_MARGIN = 1.25

#: A step run by :meth:`Gate.holding_pushed`: given (K,) nodes to hold still, (N, 3) positions
#: and what the step has to say (the volume restoration's zones, else ``()``).
HeldStep = Callable[[np.ndarray], tuple[np.ndarray, tuple]]


@dataclass(frozen=True, eq=False)
class RelaxTry:
    """One try of :meth:`Gate.relax`: the frame after the relaxation and its repair, the (K,)
    soft nodes it left newly inside bone, and whether to keep it."""

    frame: Frame
    pushed: np.ndarray
    kept: bool


@dataclass(frozen=True, eq=False)
class Finished:
    """A frame after the finishing pass: the frame, how many nodes the smoothing moved, what
    the volume restoration did per region, (N, 3) its offsets (mm; None when it did not run)
    and the seconds each step took (``relax``, ``optimize``, ``volume``, ``smooth``)."""

    frame: Frame
    smoothed_nodes: int
    zones: tuple
    bulge_mm: np.ndarray | None
    step_seconds: dict[str, float]


@dataclass(frozen=True, eq=False)
class Gate:
    """The quality gate fitted to one avatar (:meth:`fit`). What depends on the avatar only
    (relaxers, the bone surface, the volume zones, the interfaces) is built at first use and
    shared by every frame; fitted attributes end in ``_``."""

    model: FEModel
    parts: Parts
    assessor: PoseAssessor
    settings: GateSettings
    #: (N,) mean edge length around each node at rest: every bound's scale
    edges_mm_: np.ndarray
    #: (M,) the scaled Jacobian each element of a repaired frame must reach (repair_thresholds)
    repair_below_: np.ndarray

    @classmethod
    def fit(cls, model: FEModel, parts: Parts, assessor: PoseAssessor, settings: GateSettings | None = None) -> Gate:
        """The gate of ``model`` (its parts and pose assessor), with ``settings`` (default: the
        shipped :class:`GateSettings`)."""
        settings = GateSettings() if settings is None else settings
        below = repair_thresholds(assessor.rest_shapes.scaled_jacobians, settings)
        return cls(model, parts, assessor, settings, mean_edge_lengths(model), below)

    # -- shapes and bones ----------------------------------------------------------------------
    def moved(self, frame: Frame, after_mm: np.ndarray) -> Frame:
        """The frame at positions ``after_mm`` (N, 3), its shapes updated from ``frame``'s
        where the positions differ."""
        changed = np.flatnonzero(np.any(after_mm != frame.nodes_mm, axis=1))
        return Frame(after_mm, self.assessor.moved(frame.shapes, after_mm, frame.transforms, changed), frame.transforms)

    def in_bone(self, frame: Frame, nodes: np.ndarray | None = None) -> np.ndarray:
        """(K,) the soft nodes of ``frame`` inside a bone, as the quality report counts them (a
        node moving rigidly with its own segment is not tested against that segment's bone);
        ``nodes``: only these are tested (default: all)."""
        rigid = frame.shapes.deviation <= RIGID_TOL_MM
        return self.assessor.bone_test.inside(frame.nodes_mm, frame.transforms, rigid, nodes)

    def pushed_into_bone(self, frame: Frame, after: Frame) -> np.ndarray:
        """(K,) the soft nodes inside bone in ``after`` that were not in ``frame`` (the same
        pose; only the nodes that moved are tested): a skinned mesh has no contact, and in a
        squat the belly's skin lies on the flexed thigh, near its femur."""
        moved = np.flatnonzero(np.any(after.nodes_mm != frame.nodes_mm, axis=1))
        if not moved.size:
            return moved
        return np.setdiff1d(self.in_bone(after, moved), self.in_bone(frame, moved))

    def obstacles(self, frame: Frame, free: np.ndarray | None = None) -> Obstacles:
        """The bones posed in ``frame`` as obstacles for the soft tissue (:mod:`iavca.mesh.contact`):
        the nodes to keep out are the soft nodes, except those inside a bone in ``frame`` that
        move rigidly with a segment (the quality report does not count them either), so the
        relaxation's contacts also take out those skinning or the repair left inside a bone
        (female_small's standard squat: 133 after skinning, 3 after the repair, 0 after the
        relaxation; with only newly inside nodes kept out, one stayed to the end). Margins
        ``contact.MARGIN_EDGES`` of each node's mean edge length. ``free`` (K,): the nodes the
        relaxation moves, the only ones its inside test looks at (default: all)."""
        test = self.assessor.bone_test
        counted = self.in_bone(frame, free)
        already = np.setdiff1d(test.inside(frame.nodes_mm, frame.transforms, None, free), counted, assume_unique=True)

        def inside(positions: np.ndarray) -> np.ndarray:
            return np.setdiff1d(test.inside(positions, frame.transforms, None, free), already, assume_unique=True)

        return self.bone_surface_.posed(frame.nodes_mm, MARGIN_EDGES * self.edges_mm_, inside)

    # -- every frame: the repair ---------------------------------------------------------------
    def repair(self, deformed: Frame, warm_moves: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(N, 3) positions of the deformed frame after :func:`repair_frame`, started from the
        previous frame's repair offsets ``warm_moves`` ((K,) nodes, (K, 3) mm) if that leaves
        fewer elements to untangle. If the warm start leaves elements inverted, the repair runs
        again from the deformer's positions and the result with fewer inverted is kept (a warm
        start can lead the repair where it cannot finish: walking, one frame in a hundred)."""
        nodes_mm, sj = deformed.nodes_mm, deformed.scaled_jacobians
        posed = self.model.with_nodes(nodes_mm)
        first, first_sj = self._warm_start(nodes_mm, sj, warm_moves)
        common = dict(below=self.repair_below_, settings=self.settings)
        nodes, after = repair_frame(
            posed, self.parts, self.model.nodes_mm, self.edges_mm_, sj=first_sj, start_mm=first, **common
        )
        left = int(np.count_nonzero(after <= 0.0))
        if left and first is not nodes_mm:
            cold, cold_after = repair_frame(posed, self.parts, self.model.nodes_mm, self.edges_mm_, sj=sj, **common)
            cold_left = int(np.count_nonzero(cold_after <= 0.0))
            log.info("repair from the previous frame's left %d inverted; from the deformed frame %d", left, cold_left)
            if cold_left < left:
                return cold
        return nodes

    def _warm_start(self, deformed: np.ndarray, sj: np.ndarray, warm_moves) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) positions and (M,) scaled Jacobians to start the repair from: ``deformed``
        (N, 3), with the previous frame's offsets added if that leaves fewer elements to
        untangle (the offsets are within every node's bound, as the repair made them)."""
        if warm_moves is None or not warm_moves[0].size:
            return deformed, sj
        moved, offsets = warm_moves
        candidate = deformed.copy()
        candidate[moved] += offsets
        around = present(self.model.node_elements.of_many(moved), self.model.n_elements)
        candidate_sj = sj.copy()
        candidate_sj[around] = scaled_jacobians(candidate, self.model.tets[around])
        if np.count_nonzero(candidate_sj < self.repair_below_) < np.count_nonzero(sj < self.repair_below_):
            return candidate, candidate_sj
        return deformed, sj

    def repaired(self, frame: Frame, obstacles: Obstacles | None = None) -> Frame:
        """``frame`` after the repair (:func:`repair_frame`) of its elements below the repair's
        thresholds; ``obstacles``: the posed bones, to keep the moved nodes out of them."""
        if not np.any(frame.scaled_jacobians < self.repair_below_):
            return frame
        repaired, _ = repair_frame(
            self.model.with_nodes(frame.nodes_mm),
            self.parts,
            self.model.nodes_mm,
            self.edges_mm_,
            sj=frame.scaled_jacobians,
            below=self.repair_below_,
            obstacles=obstacles,
            settings=self.settings,
        )
        return self.moved(frame, repaired)

    # -- a single pose: the finishing pass ---------------------------------------------------
    def finish(self, frame: Frame, restore_volume: bool = True) -> Finished:
        """``frame`` after the finishing pass: :meth:`relax`, :meth:`optimize`,
        :meth:`restore_volume` (unless not ``restore_volume``), then :meth:`smooth`."""
        lap = Laps()
        frame = self.relax(frame).frame
        lap("relax")
        frame = self.optimize(frame).frame
        lap("optimize")
        zones, bulge = (), None
        if restore_volume:
            restored = self.restore_volume(frame)
            if restored.kept:
                bulge = restored.frame.nodes_mm - frame.nodes_mm
                frame, zones = restored.frame, restored.zones
            lap("volume")
        smoothed = self.smooth(frame)
        moved = int(np.count_nonzero(np.any(smoothed.frame.nodes_mm != frame.nodes_mm, axis=1))) if smoothed.kept else 0
        lap("smooth")
        return Finished(smoothed.frame, moved, zones, bulge, lap.seconds)

    def relax(self, frame: Frame) -> StepResult:
        """The soft tissue relaxed (:mod:`iavca.repositioning.relaxation`, the skin of the
        transition regions free: :attr:`relaxation_free_`) and whatever that inverted repaired,
        both with the posed bones as obstacles (:meth:`obstacles`). Kept if it leaves fewer
        elements below the assessor's threshold (0.2), none inverted and no soft node newly
        inside bone. If a try pushed nodes into bone (the first: more than
        ``unrepaired_pushed_above`` before its repair, which is then skipped), the relaxation
        is tried again with them and ``hold_rings`` rings around them held (up to
        ``hold_tries`` times, each holding what every earlier try pushed), and if no try with
        the skin free is kept, once more with all of the skin held (:attr:`tissue_relaxer_`).
        Not run when no more than ``relax_above_new_poor`` of the elements are newly poor."""
        s = self.settings
        threshold = self.assessor.sj_threshold
        new_poor = (frame.scaled_jacobians < threshold) & (self.assessor.rest_shapes.scaled_jacobians >= threshold)
        if np.count_nonzero(new_poor) <= s.relax_above_new_poor * len(new_poor):
            return StepResult(frame, False)
        obstacles = self.obstacles(frame)  # every try starts from ``frame``
        tried = self._relax_try(self.interior_relaxer_, frame, obstacles, "", give_up_above=s.unrepaired_pushed_above)
        held = np.zeros(0, np.int64)
        for _ in range(s.hold_tries):
            if tried.kept or not tried.pushed.size:
                break
            held = np.union1d(held, tried.pushed)
            free = self.relaxation_free_.copy()
            free[self.model.nodes_within(held, s.hold_rings)] = False
            tried = self._relax_try(
                InteriorRelaxer.fit(self.model, free), frame, obstacles, f" with {held.size} pushed nodes held"
            )
        if not tried.kept:
            tried = self._relax_try(self.tissue_relaxer_, frame, obstacles, " with the skin held")
        return StepResult(tried.frame, True) if tried.kept else StepResult(frame, False)

    def _relax_try(
        self,
        relaxer: InteriorRelaxer,
        frame: Frame,
        obstacles: Obstacles,
        how: str,
        *,
        give_up_above: int | None = None,
    ) -> RelaxTry:
        """One try of :meth:`relax`: ``relaxer`` and the repair of what it inverted, both with
        the posed bones as ``obstacles`` (the repair also lifts out most nodes the contact
        missed; around what it leaves inverted the nodes go back where they started,
        ``undo_rings``, and it runs again); logged. With ``give_up_above``, a relaxation that
        pushes more soft nodes than that into bone is dropped before its repair."""
        threshold = self.assessor.sj_threshold
        relaxed = self.moved(frame, relaxer.relax(frame.nodes_mm, obstacles=obstacles))
        if give_up_above is not None:
            pushed = self.pushed_into_bone(frame, relaxed)
            if pushed.size > give_up_above:
                log.info(
                    "interior relaxation%s: %d soft nodes pushed into bone before the repair (dropped unrepaired)",
                    how,
                    pushed.size,
                )
                return RelaxTry(relaxed, pushed, False)
        relaxed = self.repaired_or_undone(frame, relaxed, obstacles, f"interior relaxation{how}")
        pushed = self.pushed_into_bone(frame, relaxed)
        before, after = (np.count_nonzero(f.scaled_jacobians < threshold) for f in (frame, relaxed))
        inverted = np.count_nonzero(relaxed.scaled_jacobians <= 0.0)
        kept = not inverted and after < before and not pushed.size
        log.info(
            "interior relaxation%s: %d -> %d elements below %g, %d inverted, %d soft nodes pushed into bone (%s)",
            how,
            before,
            after,
            threshold,
            inverted,
            pushed.size,
            "kept" if kept else "dropped",
        )
        return RelaxTry(relaxed, pushed, kept)

    def repaired_or_undone(self, frame: Frame, moved: Frame, obstacles: Obstacles, what: str) -> Frame:
        """``moved`` (a relaxation of ``frame``) repaired (:meth:`repaired`, the bones as
        ``obstacles``); around what that leaves inverted the nodes go back where they were in
        ``frame``, ``undo_rings``, and it is repaired again; logged as ``what``."""
        out = self.repaired(moved, obstacles)
        for rings in self.settings.undo_rings:
            left = np.flatnonzero(out.scaled_jacobians <= 0.0)
            if not left.size:
                break
            back = self.model.nodes_within(self.model.tets[left], rings)
            undone = out.nodes_mm.copy()
            undone[back] = frame.nodes_mm[back]
            out = self.repaired(self.moved(frame, undone), obstacles)
            log.info(
                "%s: %d elements left inverted; %d nodes around them put back, repaired again: %d inverted",
                what,
                left.size,
                back.size,
                np.count_nonzero(out.scaled_jacobians <= 0.0),
            )
        return out

    def separate_skin(self, frame: Frame, restore_volume: bool = True) -> StepResult:
        """The skin kept out of the body (:mod:`iavca.mesh.selfcontact`). While skin nodes lie
        inside the body or on skin triangles crossing others (:class:`~iavca.mesh.overlap.Overlap`),
        the soft tissue within ``skin_contact_zone_mm`` of them relaxes as rigidly as possible with
        the skin as an obstacle for itself and what that inverts is repaired
        (:meth:`_separated`, through :meth:`holding_pushed`), kept if it leaves fewer such nodes
        and :meth:`_within_targets`; then the skin triangles still crossing are uncrossed node
        by node (:meth:`uncrossed`: a pinched crease the planes cannot part); up to
        ``skin_uncross_first_nodes`` overlapping nodes are uncrossed first. Up to
        ``skin_contact_rounds`` rounds; none when more than ``skin_contact_max_nodes`` skin nodes
        overlap (logged; the record counts them). The frame returned has its overlap counted
        (:attr:`Frame.overlap`); it is not kept when nothing overlaps. ``restore_volume``: a
        parted fold may have its volume restored (:meth:`restore_fold`)."""
        s, faces = self.settings, self.model.boundary_faces
        current = self.counted(frame)
        known = current.overlap.nodes(faces)
        if 0 < known.size <= s.skin_uncross_first_nodes:
            uncrossed = self.uncrossed(current)
            if uncrossed is not current:
                left = uncrossed.overlap.nodes(faces)
                log.info("skin contact: %d skin nodes overlapping -> %d by the uncrossing", known.size, left.size)
                current, known = uncrossed, left
        for _ in range(s.skin_contact_rounds):
            offenders = known
            if not offenders.size:
                break
            if offenders.size > s.skin_contact_max_nodes:
                log.info(
                    "skin contact: %d skin nodes overlapping, more than the %d the relaxation holds: left as they are",
                    offenders.size,
                    s.skin_contact_max_nodes,
                )
                break
            start = current

            def separate(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
                return self._separated(start, offenders, hold, restore_volume).nodes_mm, ()

            result = self.holding_pushed(separate, start, "the skin contact")
            after = self.counted(result.frame, start)
            left = after.overlap.nodes(faces)
            kept = result.kept and left.size < offenders.size and self._within_targets(after, start)
            log.info(
                "skin contact: %d skin nodes overlapping -> %d (%s)",
                offenders.size,
                left.size,
                "kept" if kept else "dropped",
            )
            if not kept:
                current = self.uncrossed(current)
                break
            current = self.uncrossed(after)
            known = current.overlap.nodes(faces)
        return StepResult(current, current.nodes_mm is not frame.nodes_mm)

    def counted(self, frame: Frame, before: Frame | None = None) -> Frame:
        """``frame`` with its self-overlap (:attr:`Frame.overlap`): as it has it, else counted
        where it differs from ``before`` (whose overlap is counted; the same pose), else over
        the whole body."""
        if frame.overlap is not None:
            return frame
        if before is not None and before.overlap is not None:
            overlap = before.overlap.after(self.model, before.nodes_mm, frame.nodes_mm)
        else:
            overlap = Overlap.of(self.model, frame.nodes_mm)
        return replace(frame, overlap=overlap)

    def uncrossed(self, frame: Frame) -> Frame:
        """``frame`` with the skin triangles that cross each other uncrossed node by node
        (:func:`~iavca.mesh.selfcontact.uncross_skin`: soft nodes, each within its mean edge
        length, keeping the needle bounds; :meth:`holding_pushed`), or ``frame`` itself when
        none cross, more than ``skin_uncross_max_pairs`` do (logged; the record counts them) or
        that is not kept; either with its overlap counted (:meth:`counted`)."""
        s = self.settings
        frame = self.counted(frame)
        pairs = frame.overlap.pairs
        crossing = len(pairs)
        if not crossing or crossing > s.skin_uncross_max_pairs:
            if crossing:
                log.info(
                    "skin contact: %d skin triangle pairs crossing, more than %d: not uncrossed",
                    crossing,
                    s.skin_uncross_max_pairs,
                )
            return frame

        def uncross(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
            done = uncross_skin(
                frame.nodes_mm,
                self.model.boundary_faces,
                self.model.tets,
                self.model.node_elements,
                self.soft_except(hold),
                self.edges_mm_,
                min_altitude_mm=s.needle_altitude_mm,
                min_dihedral_deg=s.needle_dihedral_deg,
                pairs=pairs,
            )
            return done.nodes_mm, ()

        result = self.holding_pushed(uncross, frame, "the skin uncrossing")
        return self.counted(result.frame, frame) if result.kept else frame

    def _within_targets(self, after: Frame, before: Frame) -> bool:
        """Whether ``after`` has no element inverted, its share below the assessor's threshold
        within its target (:attr:`targets_`, 1 %) or ``SHARE_BELOW_SLACK`` of ``before``'s, and
        its soft-tissue volume change within its target (3 %) or ``SOFT_VOLUME_SLACK`` of
        ``before``'s."""
        if np.any(after.scaled_jacobians <= 0.0):
            return False
        return self._keeps_targets(self.poor_and_volume(after), self.poor_and_volume(before))

    def meets_targets(self, frame: Frame, finished: tuple[float, float] | None = None) -> bool:
        """Whether ``frame`` meets the targets the finishing pass is for: no element inverted,
        no soft node inside bone (:meth:`in_bone`), and its share below the assessor's threshold
        and its soft-tissue volume change within their targets (:attr:`targets_`) or, if the
        finishing pass could not reach those, within ``SHARE_BELOW_SLACK`` /
        ``SOFT_VOLUME_SLACK`` of what it reached (``finished``: :meth:`poor_and_volume` of the
        last frame it finished). A motion's frame carried from the one before (:mod:`.carry`)
        that does needs no finishing pass of its own."""
        if np.any(frame.scaled_jacobians <= 0.0):
            return False
        return self._keeps_targets(self.poor_and_volume(frame), finished) and not self.in_bone(frame).size

    def poor_and_volume(self, frame: Frame) -> tuple[float, float]:
        """(share of elements below the assessor's threshold, magnitude of the soft-tissue
        volume change) of ``frame``."""
        poor = np.count_nonzero(frame.scaled_jacobians < self.assessor.sj_threshold) / max(self.model.n_elements, 1)
        return float(poor), abs(self.assessor.soft_volume_change(frame.shapes))

    def _keeps_targets(self, figures: tuple[float, float], reached: tuple[float, float] | None) -> bool:
        """Whether ``figures`` (:meth:`poor_and_volume`) are within the targets
        (:attr:`targets_`) or, with ``reached`` (the same figures of a frame to compare with),
        within ``SHARE_BELOW_SLACK`` / ``SOFT_VOLUME_SLACK`` of those."""
        poor_target, volume_target = self.targets_
        if reached is not None:
            poor_target = max(poor_target, reached[0] + SHARE_BELOW_SLACK)
            volume_target = max(volume_target, reached[1] + SOFT_VOLUME_SLACK)
        return figures[0] <= poor_target and figures[1] <= volume_target

    def _separated(self, frame: Frame, offenders: np.ndarray, hold: np.ndarray, restore_volume: bool = True) -> Frame:
        """One relaxation of :meth:`separate_skin` around ``offenders`` (K,), ``hold`` (H,)
        kept still, its repair and the smoothing pass over the nodes it frees (parting a fold
        squeezes the elements there: female_small's small sitting, 1.51 % below 0.2 before,
        1.69 % after the repair); where that leaves the round's bounds, :meth:`restore_fold`
        (its volume restoration only with ``restore_volume``)."""
        s, model, x = self.settings, self.model, frame.nodes_mm
        tree = cKDTree(x)

        def within(radius_mm: float) -> np.ndarray:
            mask = np.zeros(model.n_nodes, bool)
            mask[np.concatenate(tree.query_ball_point(x[offenders], radius_mm)).astype(np.int64)] = True
            return mask

        free = within(s.skin_contact_zone_mm) & ~self.parts.segmentation.node_is_bone
        free[hold] = False
        wide = within(ZONE_MARGIN * s.skin_contact_zone_mm)  # where the free nodes' skin can end up
        skin, faces = model.boundary_nodes, model.boundary_faces
        contact = SkinContact(
            faces[wide[faces].all(axis=1)],
            skin[free[skin]],
            model.tets[wide[model.tets].any(axis=1)],
            s.skin_contact_gap_edges * self.edges_mm_,
        )
        bones = self.obstacles(frame, np.flatnonzero(free))
        both = SkinAndBones(contact, bones, model.on_boundary)
        relaxed = self.moved(
            frame,
            InteriorRelaxer.fit(model, free).relax(
                x, s.skin_contact_alternations, obstacles=both, max_contacts=max(MAX_CONTACTS, s.skin_contact_max_nodes)
            ),
        )
        repaired = self.repaired_or_undone(frame, relaxed, bones, "skin contact")
        still = ~free  # the smoothing pass over the zone only
        still[hold] = True
        parted = self.moved(repaired, self._smoothing(repaired, np.flatnonzero(still), s.skin_contact_sweeps))
        if s.skin_contact_fold_rounds and not self._within_targets(parted, frame):
            return self.restore_fold(parted, offenders, hold, contact, restore_volume)
        return parted

    def restore_fold(
        self,
        parted: Frame,
        offenders: np.ndarray,
        hold: np.ndarray,
        contact: SkinContact,
        restore_volume: bool = True,
    ) -> Frame:
        """A parted fold's volume and shapes given back (:meth:`_separated`, where the parting
        left the share below 0.2 or the soft volume past the round's bounds): the skin within
        ``skin_contact_fold_mm`` of the ``offenders`` (K,) (the fold's) holds still while the
        soft-tissue volume is restored (:class:`VolumeRestorer`: it goes back elsewhere than
        into the fold), then, ``skin_contact_fold_rounds`` times, the optimization step (bones
        as obstacles, the fold's skin kept on its side of its contact planes,
        :meth:`SkinContact.planes` where it is then) and the volume restoration again; last the
        smoothing pass (:func:`improve_frame`, the finishing pass's sweeps) with the fold's skin
        held. ``hold`` (H,) stays still throughout; without ``restore_volume`` the
        optimization and the smoothing alone."""
        s, model = self.settings, self.model
        x = parted.nodes_mm
        near = cKDTree(x).query_ball_point(x[offenders], s.skin_contact_fold_mm)
        fold = np.unique(np.concatenate(near).astype(np.int64)) if len(near) else np.zeros(0, np.int64)
        fold = fold[model.on_boundary[fold]]  # the fold's skin, where the parting left it
        held = np.union1d(hold, fold)
        frame = parted
        for round_ in range(s.skin_contact_fold_rounds + 1):
            if round_:
                normals, offsets = contact.planes(frame.nodes_mm, fold)
                facing = np.any(normals != 0.0, axis=1)
                planes = Planes(fold[facing], normals[facing], offsets[facing])
                frame = self.moved(frame, self._optimized(frame, hold, self.obstacles(frame), planes))
            if restore_volume:
                restored = self.volume_restorer_.restore(frame.nodes_mm, frame.scaled_jacobians, held)
                frame = self.moved(frame, restored.nodes_mm)
        done = self.moved(frame, self._smoothing(frame, held))
        log.info(
            "skin contact: the parted fold's share below 0.2 %.2f -> %.2f %%, soft volume %+.2f -> %+.2f %%",
            100 * self.poor_and_volume(parted)[0],
            100 * self.poor_and_volume(done)[0],
            100 * self.assessor.soft_volume_change(parted.shapes),
            100 * self.assessor.soft_volume_change(done.shapes),
        )
        return done

    def touch_up(self, frame: Frame) -> Frame:
        """``frame`` after the finishing pass's :meth:`optimize` and :meth:`smooth` without its
        relaxation and volume restoration: a motion's frame carried from the one before whose
        elements have drifted below the targets (the shoulder while the arm rises) needs its
        poor elements improved, not its whole soft tissue relaxed again."""
        return self.smooth(self.optimize(frame).frame).frame

    def optimize(self, frame: Frame) -> StepResult:
        """The elements below their aim (:attr:`optimize_target_`) optimized by the repair's
        solver (:func:`optimize_frame`), only the nodes the relaxation frees moving, the bones
        as obstacles (:meth:`holding_pushed`)."""
        obstacles = self.obstacles(frame)  # every run starts from ``frame``

        def optimize(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
            return self._optimized(frame, hold, obstacles), ()

        return self.holding_pushed(optimize, frame, "the optimization pass")

    def _optimized(
        self, frame: Frame, hold: np.ndarray, obstacles: Obstacles, planes: Planes | None = None
    ) -> np.ndarray:
        """(N, 3) ``frame``'s positions after the optimization step (:func:`optimize_frame`:
        the elements below their aim, only the nodes the relaxation frees moving, ``hold`` (H,)
        still, out of the ``obstacles`` and on the outer side of ``planes`` if given)."""
        return optimize_frame(
            self.model.with_nodes(frame.nodes_mm),
            self.model.nodes_mm,
            self.edges_mm_,
            ~self.relaxation_free_,
            self.optimize_target_,
            sj=frame.scaled_jacobians,
            obstacles=obstacles,
            hold=hold,
            settings=self.settings,
            planes=planes,
        )

    def restore_volume(self, frame: Frame) -> StepResult:
        """The soft-tissue volume restored (:class:`VolumeRestorer`; :meth:`holding_pushed`);
        the result's ``zones`` say what each transition region did."""

        def restore(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
            restored = self.volume_restorer_.restore(frame.nodes_mm, frame.scaled_jacobians, hold)
            return restored.nodes_mm, restored.zones

        return self.holding_pushed(restore, frame, "the volume restoration")

    def smooth(self, frame: Frame) -> StepResult:
        """The smoothing pass (:func:`improve_frame`; :meth:`holding_pushed`)."""

        def smooth(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
            return self._smoothing(frame, hold), ()

        return self.holding_pushed(smooth, frame, "the smoothing pass")

    def _smoothing(self, frame: Frame, hold: np.ndarray, sweeps: int | None = None) -> np.ndarray:
        """(N, 3) ``frame``'s positions after the smoothing pass (:func:`improve_frame`),
        ``hold`` (H,) still, ``sweeps`` sweeps (default the settings' ``improve_sweeps``)."""
        s = self.settings if sweeps is None else replace(self.settings, improve_sweeps=sweeps)
        return improve_frame(
            self.model.with_nodes(frame.nodes_mm), self.parts, self.edges_mm_, self.interfaces_, hold=hold, settings=s
        )

    def lift_needles(self, frame: Frame) -> StepResult:
        """When an element the pose changed is below ``needle_altitude_mm`` or
        ``needle_dihedral_deg``, the elements below those bounds raised by ``needle_aim_margin``
        lifted by relocating their soft-tissue nodes one at a time
        (:func:`~iavca.mesh.relocate.relocate_needles`: no element inverts or ends worse than
        its star's worst), each within ``needle_move_mm``; :meth:`holding_pushed`. Not kept
        when there is none."""
        s = self.settings
        reach = np.full(self.model.n_nodes, s.needle_move_mm)
        aim = 1.0 + s.needle_aim_margin
        start = time.perf_counter()

        def lift(hold: np.ndarray) -> tuple[np.ndarray, tuple]:
            lifted = relocate_needles(
                frame.nodes_mm,
                self.model.tets,
                self.model.node_elements,
                self.soft_except(hold),
                reach,
                min_altitude_mm=s.needle_altitude_mm,
                min_dihedral_deg=s.needle_dihedral_deg,
                elements=aimed,
                aim=aim,
            )
            return lifted.nodes_mm, ()

        # below the aim: what the relocation works on (a move keeps every other element above
        # the bounds, so nothing else needs looking at); run only if one is below the bounds
        aimed = self.needles(frame, aim)
        if not self.needles(frame, within=aimed).size:
            return StepResult(frame, False)
        result = self.holding_pushed(lift, frame, "the needle relocation")
        log.info("needle relocation: %.2f s", time.perf_counter() - start)
        return result

    def needles(self, frame: Frame, aim: float = 1.0, within: np.ndarray | None = None) -> np.ndarray:
        """(K,) the elements of ``frame`` below ``aim`` times ``needle_altitude_mm`` or
        ``needle_dihedral_deg``, among ``within`` (default: those the pose changed; the others
        keep their rest shape, above the bounds)."""
        s = self.settings
        within = frame.shapes.changed if within is None else within
        tets = self.model.tets[within]
        return within[
            needle_elements(frame.nodes_mm, tets, aim * s.needle_altitude_mm, np.radians(aim * s.needle_dihedral_deg))
        ]

    def holding_pushed(self, step: HeldStep, frame: Frame, what: str) -> StepResult:
        """``step(hold)`` run on ``frame``, ``hold`` (K,) the nodes it must keep still: first
        none. A run that pushes soft nodes into bone (:meth:`pushed_into_bone`) is kept with
        those nodes put back where they were if that inverts nothing and pushes none, else run
        again holding every node a run pushed, up to ``pushed_tries`` runs. Returns the first
        run kept, or ``frame`` not kept (logged)."""
        hold = np.zeros(0, np.int64)
        for _ in range(self.settings.pushed_tries):
            after_mm, zones = step(hold)
            after = self.moved(frame, after_mm)
            pushed = self.pushed_into_bone(frame, after)
            if not pushed.size:
                return StepResult(after, True, zones)
            back_mm = after_mm.copy()
            back_mm[pushed] = frame.nodes_mm[pushed]
            back = self.moved(frame, back_mm)
            if not np.any(back.scaled_jacobians <= 0.0) and not self.pushed_into_bone(frame, back).size:
                log.info("%s pushed %d soft nodes into bone: put back", what, pushed.size)
                return StepResult(back, True, zones)
            hold = np.union1d(hold, pushed)
            log.info("%s pushed %d soft nodes into bone: holding them", what, pushed.size)
        log.warning("%s pushed soft nodes into bone %d times: left out", what, self.settings.pushed_tries)
        return StepResult(frame, False)

    def soft_except(self, hold: np.ndarray) -> np.ndarray:
        """(N,) bool: the soft-tissue nodes other than ``hold`` (K,), the nodes a node-by-node
        step (the needle relocation, the uncrossing) may move."""
        out = ~self.parts.segmentation.node_is_bone
        out[hold] = False
        return out

    # -- what depends on the avatar only, built at first use ----------------------------------
    def with_finishing(self, relaxation: bool = False) -> Gate:
        """This gate with what every finishing pass needs of the avatar built now (the volume
        zones, the bone surface, the interfaces, the aims) rather than in the first pose that
        finishes, and with ``relaxation`` the interior relaxer's factor too (~5 s at standard;
        else the first pose that relaxes builds it: only poses whose skinning leaves more than
        ``relax_above_new_poor`` of the elements newly poor relax, the sittings and squats, not
        a standing, walking or running pose nor a motion's frame carried from the one before);
        returns itself."""
        _ = (self.volume_restorer_, self.bone_surface_, self.interfaces_, self.optimize_target_)
        if relaxation:
            _ = self.interior_relaxer_
        return self

    @cached_property
    def targets_(self) -> tuple[float, float]:
        """(the largest share below scaled Jacobian 0.2, the largest soft-tissue volume change)
        a frame must keep, from ``targets.toml`` (:func:`~iavca.repositioning.targets.quality_targets`)."""
        bound = {t.field: t.high for t in quality_targets()}
        return float(bound["share_sj_below_0_2"]), float(bound["soft_volume_change"])

    @cached_property
    def optimize_target_(self) -> np.ndarray:
        """(M,) read-only: the scaled Jacobian each element aims at in the optimization step
        (the assessor's threshold, 0.2, or ``optimize_rest_share`` of its rest one if lower)."""
        rest = self.assessor.rest_shapes.scaled_jacobians
        out = np.minimum(self.assessor.sj_threshold, self.settings.optimize_rest_share * rest)
        out.flags.writeable = False
        return out

    @cached_property
    def bone_surface_(self) -> BoneSurface:
        """The surface of the avatar's bones (:class:`iavca.mesh.contact.BoneSurface`)."""
        return BoneSurface.of(self.model, self.parts.segmentation.node_is_bone)

    @cached_property
    def relaxation_free_(self) -> np.ndarray:
        """(N,) bool, read-only: the nodes the interior relaxation moves: soft tissue off the
        tissue interfaces (organ surfaces stay where the deformer put them) and off the skin,
        except the skin of the transition regions, which gives way where skinning squeezed the
        tissue below it (the buttocks and the backs of the thighs in sitting)."""
        free = ~self.parts.segmentation.node_is_bone
        transition = np.zeros(self.model.n_nodes, bool)
        transition[self.model.tets[self.parts.element_region >= 0]] = True
        free[self.model.on_boundary & ~transition] = False
        faces, _, other = self.interfaces_
        free[faces[other >= 0]] = False  # the faces between two materials
        free.flags.writeable = False
        return free

    @cached_property
    def interior_relaxer_(self) -> InteriorRelaxer:
        """The :class:`InteriorRelaxer` over :attr:`relaxation_free_`."""
        return InteriorRelaxer.fit(self.model, self.relaxation_free_)

    @cached_property
    def tissue_relaxer_(self) -> InteriorRelaxer:
        """The :class:`InteriorRelaxer` with all of the skin held: the last resort of :meth:`relax`."""
        free = self.relaxation_free_.copy()
        free[self.model.boundary_nodes] = False
        return InteriorRelaxer.fit(self.model, free)

    @cached_property
    def volume_restorer_(self) -> VolumeRestorer:
        """The avatar's :class:`VolumeRestorer`."""
        return VolumeRestorer.fit(self.model, self.parts.segmentation, self.parts.element_region)

    @cached_property
    def interfaces_(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The interface faces the smoothing pass's nodes slide along (:func:`smoothing_interfaces`)."""
        return smoothing_interfaces(self.model)
