"""End-to-end repositioning (the report's Figure 6): avatar -> scaled skeleton -> poses ->
deformed models, each through the quality gate.

:func:`prepare` does everything that depends on the avatar only, once: joint centres (its
``joint_centre:`` node sets, else its bone geometry), re-segmentation (:mod:`iavca.parts`),
the template skeleton scaled to it (joint centres and mass) and posed in its rest posture,
the pose mapper and the fitted deformer. :meth:`Repositioner.pose` then maps one set of
coordinate values (an OpenSim pose) to node positions and a :class:`FrameResult`.

Quality gate: a frame with inverted elements is repaired by moving soft-tissue nodes (bones and
skin fixed; :func:`iavca.smoothing.improve_quality`, then :func:`iavca.smoothing.untangle_patches`),
then, for the elements still inverted, their skin nodes too, by at most about one edge length
(the largest skin move is reported); bone nodes never move. What cannot be repaired stays
counted in the result, and the caller decides (the CLI exits non-zero in ``--strict`` mode and
says so loudly).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .model import FEModel
from .parts import Parts, parts_for
from .pose_quality import PoseQuality, assess_pose
from .posemap import PoseMapper
from .quality import scaled_jacobians
from .smoothing import improve_quality, mean_edge_lengths, untangle_patches

log = logging.getLogger(__name__)

BODY_DENSITY_KG_PER_L = 1.01
#: The deformer used unless one is named: the one with the fewest inverted elements in the
#: report's 16 case studies (measured in docs/deformers.md, "Weights (Eq. 4)").
DEFAULT_DEFORMER = "dqs"
#: The repair moves no node farther than this many of its mean edge lengths.
MAX_REPAIR_MOVE_EDGES = 1.0
#: Skin nodes of elements still inverted with the skin fixed move at most this many of their
#: mean edge lengths (the skin stays where skinning put it to within a few millimetres).
MAX_SKIN_MOVE_EDGES = 1.0
#: The per-node untangling (Nelder-Mead, ~15 ms a node) runs only for this few elements.
MAX_UNTANGLED_ELEMENTS = 1500


@dataclass(frozen=True)
class FrameResult:
    """One repositioned frame: node positions (N, 3) mm, its quality after the gate, how many
    elements were inverted before repair, how far the repair moved a skin node from where the
    deformer put it (mm), and the time it took (s)."""

    name: str
    nodes_mm: np.ndarray
    quality: PoseQuality
    inverted_before_repair: int
    seconds: float
    skin_repair_mm: float = 0.0


@dataclass(frozen=True, eq=False)
class Repositioner:
    """Everything fitted to one avatar; :meth:`pose` repositions it."""

    model: FEModel
    parts: Parts
    joints_mm: dict
    skeleton: object  # iavca.skeleton.model.Skeleton, scaled to the avatar
    osim_path: Path
    rest_values: dict
    mapper: PoseMapper
    deformer: object
    deformer_name: str

    def pose(self, values_si: dict, name: str = "", *, repair: bool = True) -> FrameResult:
        """Reposition to model coordinate values (SI units, as :meth:`Skeleton.resolve`)."""
        start = time.perf_counter()
        posed = self.skeleton.forward_kinematics(values_si)
        transforms = self.mapper.map(posed).transforms
        nodes = self.deformer.deform(transforms)
        inverted = int(np.sum(scaled_jacobians(nodes, self.model.tets) <= 0.0))
        skin_moved = 0.0
        if inverted and repair:
            deformed = nodes
            nodes = repair_frame(self.model.with_nodes(nodes), self.parts)
            skin = self.model.boundary_nodes
            skin_moved = float(np.linalg.norm(nodes[skin] - deformed[skin], axis=1).max())
        quality = assess_pose(self.model, nodes, self.parts.segmentation, transforms)
        if quality.n_inverted:
            log.warning("%s: %d inverted elements remain after repair", name or "frame", quality.n_inverted)
        return FrameResult(name, nodes, quality, inverted, time.perf_counter() - start, skin_moved)


def pose_frames(skeleton, name: str) -> tuple[list[float], list]:
    """([0.0], [resolved values]) of a named pose; a pose shipped as a motion (walking,
    running) gives its middle frame."""
    from .skeleton.cli import named_pose
    from .skeleton.model import resolve_motion
    from .skeleton.motion import read_motion

    frames = resolve_motion(skeleton, read_motion(named_pose(name)))
    return [0.0], [frames[len(frames) // 2]]


def motion_frames(skeleton, path, *, map_name: str | None = None, start_s: float | None = None, end_s: float | None = None, stride: int = 1,
                  strict: bool = False) -> tuple[list[float], list]:
    """(times s, resolved values per frame) of a ``.mot``, through a coordinate map if given,
    windowed and strided."""
    from .skeleton.model import resolve_motion
    from .skeleton.motion import apply_map, load_map, read_motion

    motion = read_motion(path)
    if map_name:
        motion = apply_map(motion, load_map(map_name))
    motion = motion.window(start_s=start_s, end_s=end_s, stride=stride)
    return list(motion.times_s), resolve_motion(skeleton, motion, strict=strict)


def repair_frame(posed: FEModel, parts: Parts) -> np.ndarray:
    """Untangle a deformed frame. First the soft-tissue nodes move with bone and skin nodes
    fixed; where elements stay inverted (most then have three or four nodes on the skin: thin
    elements at a skin fold), their skin nodes are freed as well and may move up to
    ``MAX_SKIN_MOVE_EDGES`` of their mean edge length. Bone nodes never move."""
    fixed = parts.segmentation.node_is_bone.copy()
    fixed[posed.boundary_nodes] = True
    nodes = _untangle_free(posed, fixed, MAX_REPAIR_MOVE_EDGES)
    left = np.flatnonzero(scaled_jacobians(nodes, posed.tets) <= 0.0)
    if not left.size:
        return nodes
    skin = np.zeros(posed.n_nodes, bool)
    skin[posed.boundary_nodes] = True
    around = np.unique(posed.tets[left])
    freed = around[skin[around] & ~parts.segmentation.node_is_bone[around]]  # bone nodes never move
    if not freed.size:
        return nodes
    loose = fixed.copy()
    loose[freed] = False
    log.info("repair: %d elements still inverted with their skin fixed; freeing %d skin nodes around them", left.size, freed.size)
    return _untangle_free(posed.with_nodes(nodes), loose, MAX_SKIN_MOVE_EDGES, origin=posed.nodes_mm, skin=freed)


def _untangle_free(posed: FEModel, fixed: np.ndarray, max_move_edges: float, *, origin: np.ndarray | None = None,
                   skin: np.ndarray | None = None) -> np.ndarray:
    """Smoothing of the free nodes of inverted elements, then per-node untangling of the last
    few; a freed skin node ends at most ``max_move_edges`` from ``origin`` (its deformed
    position)."""
    smoothed = improve_quality(posed, fixed, threshold=1e-3, sweeps=30, n_random=8, max_move_edges=max_move_edges)
    nodes = smoothed.nodes_mm
    if 0 < smoothed.below_after <= MAX_UNTANGLED_ELEMENTS:  # the per-node solver is for the last few
        nodes = untangle_patches(posed.with_nodes(nodes), fixed, rounds=5)
    elif smoothed.below_after:
        log.warning("%d elements still inverted: too many for the per-node untangling (at most %d)", smoothed.below_after, MAX_UNTANGLED_ELEMENTS)
    if skin is not None and origin is not None and skin.size:  # keep freed skin nodes close to the skinned surface
        step = nodes[skin] - origin[skin]
        limit = max_move_edges * mean_edge_lengths(posed)[skin]
        length = np.linalg.norm(step, axis=1)
        over = length > limit
        if over.any():
            nodes[skin[over]] = origin[skin[over]] + step[over] * (limit[over] / length[over])[:, None]
    return nodes


def avatar_mass_kg(model: FEModel) -> float:
    """Mass from the enclosed volume at the whole-body density (1.01 kg/L)."""
    return float(model.volumes_mm3.sum() / 1e6 * BODY_DENSITY_KG_PER_L)


def prepare(model: FEModel, workdir: str | Path, *, deformer: str = DEFAULT_DEFORMER, mass_kg: float | None = None, osim: str | Path | None = None,
            joints_mm: dict | None = None) -> Repositioner:
    """Fit everything to ``model``; the scaled skeleton is written into ``workdir``."""
    from .plugins import create_deformer
    from .segment_cli import avatar_joints
    from .skeleton.model import Skeleton
    from .skeleton.rest import estimate_rest_pose
    from .skeleton.scale import scale_skeleton

    workdir = Path(workdir)
    joints = joints_mm if joints_mm is not None else avatar_joints(model)[0]
    parts = parts_for(model, joints)
    rest_deg = estimate_rest_pose(joints)
    if osim is None:
        osim = workdir / "skeleton.osim"
        mass = mass_kg if mass_kg is not None else avatar_mass_kg(model)
        result = scale_skeleton(joints, mass, osim, rest_pose_deg=rest_deg, overwrite=True)
        log.info("skeleton scaled to the avatar: %.1f kg, largest joint-centre error %.2e mm", mass, result.max_error_mm)
    skeleton = Skeleton(osim)
    resolved, rest_poses = skeleton.pose(rest_deg, degrees=True)
    mapper = PoseMapper(rest_poses, skeleton.joint_child)
    start = time.perf_counter()
    fitted = create_deformer(deformer).fit(model, parts.segmentation, None)
    log.info("deformer %s fitted in %.1f s", deformer, time.perf_counter() - start)
    return Repositioner(model, parts, joints, skeleton, Path(osim), dict(resolved.values), mapper, fitted, deformer)
