"""End-to-end repositioning (the report's Figure 6): avatar -> scaled skeleton -> poses ->
deformed models, each through the quality gate.

:func:`prepare` does everything that depends on the avatar only, once: joint centres (its
``joint_centre:`` node sets, else its bone geometry), re-segmentation (:mod:`iavca.anatomy.parts`),
the template skeleton scaled to it (joint centres and mass) and posed in its rest posture,
the pose mapper, the fitted deformer and the fitted quality gate (:mod:`iavca.repositioning.gate`).
:meth:`Repositioner.pose` then maps one set of coordinate values (an OpenSim pose) to node
positions and a :class:`FrameResult`.

Quality gate: a frame with inverted elements is repaired by moving soft-tissue nodes (bones and
skin fixed), then, for the elements still inverted, their skin nodes too, within bounds of a few
edge lengths (:func:`iavca.repositioning.repair.repair_frame`); bone nodes never move. A pose
then gets the finishing pass (:meth:`iavca.repositioning.gate.Gate.finish`); a motion's frames
after the first start from the frame before's correction (:mod:`.carry`) and finish only where
that misses the targets. Every frame then gets the skin contact
(:meth:`~iavca.repositioning.gate.Gate.separate_skin`) and ends with its needle elements
relocated (:meth:`~iavca.repositioning.gate.Gate.lift_needles`); ``fast`` keeps skinning,
repair and the needle lift only. What cannot be
repaired stays counted in the result, and the caller decides (the CLI exits non-zero in
``--strict`` mode and says so loudly).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..anatomy.parts import Parts, parts_for
from ..deform import Deformer
from ..errors import InputError
from ..mesh.model import FEModel
from ..skeleton.posemap import PoseMapper
from .carry import Correction, leading_segments, node_rotations
from .fidelity import BoneFits, Fidelity, measure
from .frame import Frame, Laps
from .gate import Gate
from .pose_quality import PoseAssessor, PoseQuality
from .settings import GateSettings
from .volume import ZoneChange

if TYPE_CHECKING:  # the OpenSim bindings load with the skeleton, at the first prepare()
    from ..skeleton.drive import TemplateDriver, UserDriver
    from ..skeleton.model import Skeleton

log = logging.getLogger(__name__)

BODY_DENSITY_KG_PER_L = 1.01
#: The deformer used unless one is named: the one with the fewest inverted elements in the
#: report's 16 case studies (docs/deformers.md, "Weights (Eq. 4)").
DEFAULT_DEFORMER = "dqs"


@dataclass(frozen=True)
class FrameResult:
    """One repositioned frame: node positions (N, 3) mm, its quality after the gate, how many
    elements were inverted before repair, how far the gate (repair and smoothing) moved a skin
    node from where the deformer put it (mm), and the time it took (s)."""

    name: str
    nodes_mm: np.ndarray
    quality: PoseQuality
    inverted_before_repair: int
    seconds: float
    skin_repair_mm: float = 0.0
    #: (K,) the nodes the repair moved and (K, 3) how far (mm): the next frame of a motion starts
    #: its repair from the same offsets.
    repair_moves: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros((0, 3)))  # never written to
    #: nodes the final smoothing pass moved (0 when it did not run)
    smoothed_nodes: int = 0
    #: what the volume restoration did per transition region (empty when it did not run)
    volume_zones: tuple[ZoneChange, ...] = ()
    #: how closely the bones follow the user's OpenSim model (None when the template drives)
    fidelity: Fidelity | None = None
    #: seconds per step of the frame: ``deform``, ``repair``, the finishing pass's ``relax``,
    #: ``optimize``, ``volume`` and ``smooth`` (when they ran), ``skin`` (the skin contact),
    #: ``needles``, ``touch_up`` (a carried frame's needles optimized, :meth:`Repositioner.pose`), ``assess``
    step_seconds: Mapping[str, float] = field(default_factory=dict)
    #: how the frame was finished: ``"full"`` (the finishing pass), ``"carried"`` (a motion's
    #: frame that met the targets from the frame before's correction, :mod:`.carry`) or
    #: ``"none"`` (skinning, repair and the needle lift only: ``--fast``, or ``improve`` off)
    finishing: str = "none"
    #: the gate's correction of this frame, for the next frame of a motion to start from
    #: (None when the frame was not finished)
    correction: Correction | None = None

    @property
    def bulge_mm(self) -> float:
        """The volume restoration's largest skin offset (mm; negative: inwards), 0 if none."""
        return max((z.offset_mm for z in self.volume_zones), key=abs, default=0.0)

    def without_positions(self) -> FrameResult:
        """This result without its node positions and repair offsets (what a motion keeps of
        a frame once its positions are written)."""
        return replace(self, nodes_mm=np.zeros((0, 3)), repair_moves=FrameResult.repair_moves, correction=None)


@dataclass(frozen=True, eq=False)
class Repositioner:
    """Everything fitted to one avatar; :meth:`pose` repositions it."""

    model: FEModel
    parts: Parts
    joints_mm: dict
    skeleton: Skeleton  # whose coordinates a pose gives: the template scaled to the avatar, or the user's model
    osim_path: Path  # the scaled template (or the iavca skeleton given)
    rest_values: dict  # ``skeleton``'s coordinates (SI) at the avatar's rest posture
    mapper: PoseMapper  # the template's, at the avatar's rest pose
    deformer: Deformer  # fitted to the avatar
    deformer_name: str
    assessor: PoseAssessor
    gate: Gate
    driver: TemplateDriver | UserDriver  # coordinate values -> segment transforms
    bone_fits: BoneFits | None = None  # for the fidelity of a user's model (None: the template drives)

    def driven_by(self, osim: str | Path | Skeleton, body_map: str | Path | None = None) -> Repositioner:
        """This avatar driven by a user's OpenSim model instead (a file or a loaded
        :class:`Skeleton`; see :func:`prepare`'s ``osim``): everything fitted to the avatar is
        shared, the model is registered to it."""
        from ..skeleton.model import Skeleton

        user = osim if isinstance(osim, Skeleton) else Skeleton(osim)
        driver = _user_driver(user, body_map, self.mapper, self.driver.template, self.parts.segmentation.segments)
        return replace(
            self,
            skeleton=user,
            rest_values=dict(driver.registration.reference_si),
            driver=driver,
            bone_fits=self.bone_fits or BoneFits.fit(self.model.nodes_mm, self.parts.segmentation),
        )

    @property
    def user_model(self) -> bool:
        """Whether a user's own OpenSim model (not the template) drives the avatar."""
        return bool(self.driver.pairs)

    def pose(
        self,
        values_si: dict,
        name: str = "",
        *,
        repair: bool = True,
        warm_start: FrameResult | None = None,
        improve: bool = False,
        restore_volume: bool = True,
        skin_contact: bool = True,
    ) -> FrameResult:
        """Reposition to model coordinate values (SI units, as :meth:`Skeleton.resolve`).

        :param warm_start: the previous frame of a motion. With ``improve``, if it was finished
            its correction is laid onto this frame (:mod:`.carry`): if that meets the finishing
            pass's targets (:meth:`Gate.meets_targets`, after a repair where it leaves elements
            inverted) the frame needs no finishing pass (``finishing="carried"``); where the
            needle lift then leaves elements below its bounds, the carried frame is optimized and
            smoothed (:meth:`Gate.touch_up`) and its skin contact and lift run again. Else its
            repair offsets are tried as the starting point of this frame's repair (kept only if
            they leave fewer elements to untangle), which makes a smooth motion's repairs short.
        :param improve: end with the finishing pass (:meth:`iavca.repositioning.gate.Gate.finish`,
            unless carried from ``warm_start``): the soft tissue's interior relaxed, its poor
            elements optimized, its volume restored, then smoothed.
        :param restore_volume: with ``improve``, restore the volume (else only smooth).
        :param skin_contact: keep the skin out of the body where it overlaps itself
            (:meth:`iavca.repositioning.gate.Gate.separate_skin`, 1-5 s at standard where a
            walking or running frame's armpits overlap).

        Every frame counts its skin nodes inside the body and its crossing skin triangles
        (:mod:`iavca.mesh.overlap`: ``quality.skin_nodes_inside_body``, ``skin_faces_crossing``).
        """
        start = time.perf_counter()
        lap = Laps()
        driven = self.driver.drive(values_si)
        transforms = driven.transforms
        deformed = self.deformer.deform(transforms)
        frame = Frame(deformed, self.assessor.shapes(deformed, transforms), transforms)
        inverted = int(np.sum(frame.scaled_jacobians <= 0.0))
        lap("deform")
        rotations = node_rotations(transforms, self.parts.segmentation.segments, self.leading_) if improve else None
        carried = None
        if improve and warm_start is not None and warm_start.correction is not None:
            carried = self._carried(frame, warm_start.correction, rotations, name)
            lap("carry")
        skin_moved, moves = 0.0, FrameResult.repair_moves
        smoothed, zones, bulge, finishing = 0, (), None, "none"
        if carried is not None:
            frame, moves, finishing = carried, warm_start.repair_moves, "carried"
            bulge = warm_start.correction.bulge_onto(rotations)
        else:
            if inverted and repair:
                nodes = self.gate.repair(frame, warm_start.repair_moves if warm_start is not None else None)
                moved = np.flatnonzero(np.any(nodes != deformed, axis=1))
                moves = (moved, nodes[moved] - deformed[moved])
                frame = Frame(nodes, self.assessor.moved(frame.shapes, nodes, transforms, moved), transforms)
            lap("repair")
            if improve:
                finished = self.gate.finish(frame, restore_volume)
                frame, smoothed, zones = finished.frame, finished.smoothed_nodes, finished.zones
                bulge = finished.bulge_mm
                lap.seconds.update(finished.step_seconds)
                lap.restart()
                finishing = "full"
        ended = self._contact_and_needles(frame, skin_contact, lap, restore_volume)
        left = self.gate.needles(ended) if carried is not None else np.zeros(0, np.int64)
        if left.size:
            # the correction does not follow a joint flexing on (the running's swing knee): a
            # cluster of squeezed elements the lift cannot open; optimized, they open
            touched = self.gate.touch_up(carried)
            lap("touch_up")
            if self.gate.meets_targets(touched, warm_start.correction.finished):
                retried = self._contact_and_needles(touched, skin_contact, lap, restore_volume)
                if self.gate.needles(retried).size < left.size:
                    log.info("%s: needles left by the carried correction: optimized and smoothed", name or "frame")
                    ended = retried
        frame = ended
        skin = self.model.boundary_nodes
        nodes = frame.nodes_mm
        if nodes is not deformed:  # how far the gate moved a skin node from where it was meant to be
            meant = deformed[skin] if bulge is None else deformed[skin] + bulge[skin]
            skin_moved = float(np.linalg.norm(nodes[skin] - meant, axis=1).max())
        quality = self.assessor.assess(nodes, transforms, shapes=frame.shapes, overlap=frame.overlap)
        if quality.n_inverted:
            log.warning("%s: %d inverted elements remain after repair", name or "frame", quality.n_inverted)
        fidelity = None if self.bone_fits is None else measure(self.bone_fits, self.driver, driven, nodes)
        correction = None
        if improve:
            finished = (quality.share_sj_below_threshold, abs(quality.soft_volume_change))
            if carried is not None:
                finished = warm_start.correction.finished
            correction = Correction.of(nodes, deformed, rotations, finished, bulge)
        lap("assess")
        return FrameResult(
            name,
            nodes,
            quality,
            inverted,
            time.perf_counter() - start,
            skin_moved,
            moves,
            smoothed,
            zones,
            fidelity,
            lap.seconds,
            finishing,
            correction,
        )

    def _contact_and_needles(self, frame: Frame, skin_contact: bool, lap: Laps, restore_volume: bool = True) -> Frame:
        """``frame`` after the skin contact (if ``skin_contact``: :meth:`Gate.separate_skin`, a
        parted fold's volume restored with ``restore_volume``) and the needle lift
        (:meth:`Gate.lift_needles`; the skin uncrossed again where the lift moved skin nodes),
        with its overlap counted (:meth:`Gate.counted`)."""
        if skin_contact:
            frame = self.gate.separate_skin(frame, restore_volume).frame
            lap("skin")
        lifted = self.gate.lift_needles(frame).frame
        lap("needles")
        skin = self.model.boundary_nodes
        lifted = self.gate.counted(lifted, frame)  # where the lift moved nodes, if the skin step counted
        if skin_contact and np.any(lifted.nodes_mm[skin] != frame.nodes_mm[skin]):
            lifted = self.gate.uncrossed(lifted)  # a needle's lift can make two skin triangles cross again
            lap("skin")
        return lifted

    @cached_property
    def leading_(self) -> np.ndarray:
        """(N,) the segment each node follows most (:func:`~iavca.repositioning.carry.leading_segments`)."""
        return leading_segments(self.parts.segmentation)

    def _carried(self, deformed: Frame, correction: Correction, rotations: np.ndarray, name: str) -> Frame | None:
        """The ``deformed`` frame with the previous frame's ``correction`` laid on, its nodes'
        segments turned by ``rotations`` (N, 3, 3; :mod:`.carry`), repaired where that leaves
        elements inverted (the bones as obstacles), if it then meets the finishing pass's
        targets (:meth:`Gate.meets_targets`), or does after :meth:`Gate.touch_up`; else None
        (logged)."""
        gate = self.gate
        frame = gate.moved(deformed, correction.onto(deformed.nodes_mm, rotations))
        if np.any(frame.scaled_jacobians <= 0.0):
            frame = gate.repaired(frame, gate.obstacles(frame))
        if gate.meets_targets(frame, correction.finished):
            return frame
        if not np.any(frame.scaled_jacobians <= 0.0):
            frame = gate.touch_up(frame)
            if gate.meets_targets(frame, correction.finished):
                log.info("%s: the correction carried on, optimized and smoothed, meets the targets", name or "frame")
                return frame
        log.info("%s: the previous frame's correction misses the targets here: finishing the frame", name or "frame")
        return None

    def poses(
        self,
        frames_si,
        names,
        *,
        workers: int = 1,
        improve: bool = False,
        restore_volume: bool = True,
        skin_contact: bool = True,
    ) -> Iterator[FrameResult]:
        """:meth:`pose` of each frame of a motion, in order (``frames_si``: coordinate values
        per frame, ``names`` one per frame), each repair started from the previous frame's.

        :param workers: forked processes sharing the frames (:func:`iavca.repositioning.interleave.interleaved`):
            worker ``w`` of ``W`` takes frames ``w, w + W, ...``, each repair then starting
            from the frame ``W`` before (results depend on ``W`` within the repair's bounds).
        :param improve: as :meth:`pose`'s, for every frame (and ``restore_volume``, ``skin_contact``).
        """
        from functools import partial

        from .interleave import interleaved

        return interleaved(
            partial(self._chain, improve=improve, restore_volume=restore_volume, skin_contact=skin_contact),
            list(zip(frames_si, names)),
            workers,
        )

    def _chain(
        self,
        frames: list[tuple[dict, str]],
        *,
        improve: bool = False,
        restore_volume: bool = True,
        skin_contact: bool = True,
    ) -> Iterator[FrameResult]:
        """:meth:`pose` of each (values, name) in turn, each warm-started from the last."""
        previous = None
        for values, name in frames:
            previous = self.pose(
                values,
                name,
                warm_start=previous,
                improve=improve,
                restore_volume=restore_volume,
                skin_contact=skin_contact,
            )
            yield previous


def stream_positions(
    results: Iterable[FrameResult], kept: list, *, keep_positions: bool, after=None
) -> Iterator[np.ndarray]:
    """Yield each frame result's node positions (N, 3) mm, appending the result to ``kept``
    (without its positions unless ``keep_positions``: a motion streams them to its XDMF
    series and keeps only the figures); ``after()`` is called once per frame (a progress bar)."""
    for result in results:
        kept.append(result if keep_positions else result.without_positions())
        if after is not None:
            after()
        yield result.nodes_mm


def pose_frames(skeleton, name: str) -> tuple[list[float], list]:
    """([0.0], [resolved values]) of a named pose; a pose shipped as a motion (walking,
    running) gives its middle frame."""
    from ..skeleton.model import resolve_motion
    from ..skeleton.motion import read_motion
    from ..skeleton.poses import named_pose

    frames = resolve_motion(skeleton, read_motion(named_pose(name)))
    return [0.0], [frames[len(frames) // 2]]


def set_frames(skeleton, values: Mapping[str, float], *, strict: bool = False) -> tuple[list[float], list]:
    """([0.0], [resolved values]) of a pose given by coordinate values (degrees for rotations,
    metres for translations; the others at their defaults), clamped to the ranges of motion
    unless ``strict`` (then :class:`~iavca.skeleton.model.PoseError`)."""
    return [0.0], [skeleton.resolve(values, degrees=True, strict=strict)]


def motion_frames(
    skeleton,
    path,
    *,
    map_name: str | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    stride: int = 1,
    rate_hz: float | None = None,
    strict: bool = False,
) -> tuple[list[float], list]:
    """(times s, resolved values per frame) of a ``.mot``, through a coordinate map if given,
    windowed and strided, or resampled linearly at ``rate_hz``."""
    from ..skeleton.model import resolve_motion
    from ..skeleton.motion import apply_map, load_map, read_motion

    motion = read_motion(path)
    if map_name:
        motion = apply_map(motion, load_map(map_name))
    motion = motion.window(start_s=start_s, end_s=end_s, stride=stride, rate_hz=rate_hz)
    return list(motion.times_s), resolve_motion(skeleton, motion, strict=strict)


def named_poses_refused(field: str, names: str) -> InputError:
    """The error for named poses with a user's model driving (they are the template's values)."""
    return InputError(
        "the named poses are the template's coordinate values, not those of the model given",
        field=field,
        expected="with a user's model: a motion, or coordinate values in its own coordinates",
        actual=names,
    )


def finishing_on(asked: bool | None = None, fast: bool = False) -> bool:
    """Whether frames get the steps that cost time (the finishing pass, the skin contact):
    ``asked`` if given, else unless ``fast`` (a motion's frames then carry the correction of
    the frame before, :mod:`.carry`, and finish only where that misses the targets)."""
    return (not fast) if asked is None else bool(asked)


def avatar_mass_kg(model: FEModel) -> float:
    """Mass from the enclosed volume at the whole-body density (1.01 kg/L)."""
    return float(model.volumes_mm3.sum() / 1e6 * BODY_DENSITY_KG_PER_L)


def prepare(
    model: FEModel,
    workdir: str | Path,
    *,
    deformer: str = DEFAULT_DEFORMER,
    mass_kg: float | None = None,
    osim: str | Path | None = None,
    body_map: str | Path | None = None,
    joints_mm: dict | None = None,
    settings: GateSettings | None = None,
    finishing: bool | Literal["relaxation"] = False,
) -> Repositioner:
    """Fit everything to ``model``; the scaled skeleton is written into ``workdir``.

    :param osim: the OpenSim model whose coordinates drive the avatar: iavca's own skeleton
        (already scaled to this avatar), or a user's model of a family with a body map
        (:mod:`iavca.skeleton.bodymap`; registered to the avatar and driving it through
        :class:`~iavca.skeleton.drive.UserDriver`). Default: the template scaled to the avatar.
    :param body_map: for a user's model, its body map (shipped name or TOML file; default: the
        shipped map that explains all of its bodies).
    :param settings: the quality gate's bounds (default :class:`GateSettings`).
    :param finishing: build what the finishing pass needs of the avatar now
        (:meth:`Gate.with_finishing`; ~4 s at standard), for poses that will finish, so that
        their times hold only their own work; else the first pose that finishes builds it.
        ``"relaxation"``: the interior relaxer's factor too (~5 s more), which only the poses
        that relax need (else the first of them builds it).
    :raises BodyMapError: a user's model no shipped map explains (naming the bodies), or a map
        that does not fit it.
    """
    from ..anatomy.joint_centres import avatar_joints
    from ..plugins import create_deformer
    from ..skeleton.drive import TemplateDriver
    from ..skeleton.model import Skeleton
    from ..skeleton.rest import estimate_rest_pose
    from ..skeleton.scale import scale_skeleton

    workdir = Path(workdir)
    _ = (
        model.node_elements,
        model.boundary_nodes,
        model.label_index,
    )  # build the topology caches once: every frame's copy shares them
    joints = joints_mm if joints_mm is not None else avatar_joints(model)[0]
    parts = parts_for(model, joints)
    rest_deg = estimate_rest_pose(joints)
    user = Skeleton(osim) if osim is not None else None  # a user's file: checked before OpenSim reads it
    given = user is not None and _is_template_family(user)
    if not given:
        osim = workdir / "skeleton.osim"
        mass = mass_kg if mass_kg is not None else avatar_mass_kg(model)
        result = scale_skeleton(joints, mass, osim, rest_pose_deg=rest_deg, overwrite=True)
        log.info(
            "skeleton scaled to the avatar: %.1f kg, largest joint-centre error %.2e mm", mass, result.max_error_mm
        )
    skeleton = user if given else Skeleton(osim, check=False)  # the one iavca scaled needs no check
    resolved, rest_poses = skeleton.pose(rest_deg, degrees=True)
    if not given:  # the avatar's bones as the scaled skeleton's geometry (a user's model is left alone)
        from ..skeleton.geometry import attach_bone_geometry
        from ..skeleton.posemap import FrameMap

        seg = parts.segmentation
        attach_bone_geometry(
            osim,
            model.nodes_mm,
            model.tets,
            seg.node_segment,
            seg.node_is_bone,
            seg.segments,
            rest_poses,
            FrameMap.default(),
        )
    mapper = PoseMapper(rest_poses, skeleton.joint_child)
    start = time.perf_counter()
    fitted = create_deformer(deformer).fit(model, parts.segmentation, None)
    log.info("deformer %s fitted in %.1f s", deformer, time.perf_counter() - start)
    from ..io.materials import element_wave_speeds, load_materials

    assessor = PoseAssessor.fit(model, parts.segmentation, wave_speed_m_s=element_wave_speeds(model, load_materials()))
    rep = Repositioner(
        model=model,
        parts=parts,
        joints_mm=joints,
        skeleton=skeleton,
        osim_path=Path(osim),
        rest_values=dict(resolved.values),
        mapper=mapper,
        deformer=fitted,
        deformer_name=deformer,
        assessor=assessor,
        gate=Gate.fit(model, parts, assessor, settings),
        driver=TemplateDriver(skeleton, mapper),
    )
    if finishing:
        start = time.perf_counter()
        rep.gate.with_finishing(relaxation=finishing == "relaxation")
        log.info("the finishing pass fitted to the avatar in %.1f s", time.perf_counter() - start)
    return rep.driven_by(user, body_map) if user is not None and not given else rep


def _is_template_family(skeleton) -> bool:
    """Whether a model has the template's bodies (iavca's own skeleton, e.g. one it scaled)."""
    from ..data import package_toml

    return set(skeleton.bodies) == set(package_toml("iavca.skeletons", "segments.toml"))


def _user_driver(user, body_map, mapper: PoseMapper, template, compared):
    """A :class:`~iavca.skeleton.drive.UserDriver` for a user's model, with its body map named
    or detected, reporting on the ``compared`` segments; a model no shipped map explains is
    refused, naming its unexplained bodies."""
    from ..skeleton.bodymap import BodyMapError, detect_body_map, load_body_map, shipped_body_maps, unexplained_bodies
    from ..skeleton.drive import UserDriver

    if body_map is not None:
        chosen = load_body_map(body_map)
    else:
        chosen = detect_body_map(user.bodies)
        if chosen is None:
            left, closest = unexplained_bodies(user.bodies)
            hint = f"closest shipped map: {closest.name} ({closest.source})" if closest else "no shipped map is close"
            shipped = ", ".join(sorted(shipped_body_maps()))
            raise BodyMapError(
                f"no body map for this model: no shipped map ({shipped}) explains its bodies "
                f"{', '.join(left)}; {hint}. Write a body map for it (docs/skeleton.md, 'Your own OpenSim model') "
                "and pass it with --map FILE.toml",
                path=user.path,
            )
    log.info("%s drives the avatar through the body map %s (%s)", user.path.name, chosen.name, chosen.source)
    return UserDriver.fit(user, chosen, mapper, template, compared)


def reposition(
    avatar: FEModel | str | Path,
    pose: str | Mapping[str, float] | None = None,
    *,
    motion: str | Path | None = None,
    map_name: str | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    stride: int = 1,
    rate_hz: float | None = None,
    deformer: str = DEFAULT_DEFORMER,
    resolution: str = "standard",
    osim: str | Path | None = None,
    body_map: str | Path | None = None,
    improve: bool | None = None,
    workdir: str | Path | None = None,
    workers: int = 1,
    restore_volume: bool = True,
    skin_contact: bool | None = None,
    fast: bool = False,
) -> list[FrameResult]:
    """Reposition an avatar to one pose or through a motion, in one call (:func:`prepare`, then
    :meth:`Repositioner.poses`; use those to stream a long motion instead of keeping it).

    :param avatar: an :class:`FEModel`, a file in any registered format, or ``"preset:NAME"``
        (an embedded avatar at ``resolution``).
    :param pose: a named pose (:func:`iavca.skeleton.poses.named_poses`: standing, walking,
        running, sitting, squatting) or coordinate name -> value (degrees for angles, metres for
        translations; unnamed coordinates keep their defaults, out-of-range ones are clamped).
    :param motion: a ``.mot`` file instead: through the coordinate map ``map_name`` if given,
        windowed to ``start_s``-``end_s``, every ``stride``-th frame or resampled at ``rate_hz``.
    :param osim: the OpenSim model whose coordinates ``pose`` and ``motion`` give: a user's model
        of a known family (registered to the avatar, see :func:`prepare`) or iavca's scaled
        skeleton; default the template scaled to the avatar.
    :param body_map: with a user's model, its body map (default: detected); ``map_name`` is then
        not used (the motion is in the model's own coordinates).
    :param improve: end each frame's quality gate with the finishing pass, the soft-tissue
        volume restored and the smoothing pass (a motion's frames after the first carry the
        frame before's correction and finish only where that misses the targets; default: yes
        unless ``fast``).
    :param restore_volume: with the finishing pass, restore the volume (else only smooth).
    :param skin_contact: keep the skin out of the body where it overlaps itself
        (:meth:`Repositioner.pose`; default: yes unless ``fast``).
    :param fast: the defaults of ``improve`` and ``skin_contact`` off: skinning, the repair and
        the needle lift only (~0.5 s a standard frame; the targets are not held).
    :param workdir: where the scaled skeleton is written (default: a temporary directory,
        removed afterwards).
    :returns: one :class:`FrameResult` per frame: node positions (N, 3) mm and quality.
    :raises InputError: neither or both of ``pose`` and ``motion``; unknown names and bad
        files raise the errors of the functions they reach.
    """
    import tempfile

    from ..avatars.load import load_avatar

    if (pose is None) == (motion is None):
        raise InputError(
            "say what to reposition to",
            field="pose/motion",
            expected="a pose or a motion",
            actual="both" if pose is not None else "neither",
        )
    model = avatar if isinstance(avatar, FEModel) else load_avatar(str(avatar), resolution)
    with tempfile.TemporaryDirectory(prefix="iavca-") as scratch:
        rep = prepare(
            model,
            workdir if workdir is not None else scratch,
            deformer=deformer,
            osim=osim,
            body_map=body_map,
            finishing=finishing_on(improve, fast),
        )
        if rep.user_model:
            map_name = None
            if isinstance(pose, str):
                raise named_poses_refused("pose", pose)
        if motion is not None:
            _, frames = motion_frames(
                rep.skeleton, motion, map_name=map_name, start_s=start_s, end_s=end_s, stride=stride, rate_hz=rate_hz
            )
            names = [f"{Path(motion).stem}[{k}]" for k in range(len(frames))]
        elif isinstance(pose, str):
            frames, names = pose_frames(rep.skeleton, pose)[1], [pose]
        else:
            frames, names = [rep.skeleton.resolve(pose)], ["pose"]
        return list(
            rep.poses(
                [f.values for f in frames],
                names,
                workers=workers,
                improve=finishing_on(improve, fast),
                restore_volume=restore_volume,
                skin_contact=finishing_on(skin_contact, fast),
            )
        )
