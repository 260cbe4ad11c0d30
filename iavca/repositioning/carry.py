"""A motion's frames started from the frame before: the quality gate's correction of a frame
(its final positions minus the deformer's) is kept in the frame of the segment each node
mostly follows and laid onto the next frame's deformed positions, turned with that segment.

In a smooth motion two frames differ by a few degrees at each joint, so the correction that
met every target in one (the relaxation, the optimization, the volume restored, the skin
parted, the needles lifted) nearly meets them in the next: the frame then needs only what
changed (:meth:`iavca.repositioning.pipeline.Repositioner.pose`, ``finishing="carried"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..anatomy.segmentation import Segmentation
from ..mesh.topology import readonly
from ..skeleton.transforms import SegmentTransforms


def leading_segments(segmentation: Segmentation) -> np.ndarray:
    """(N,) index into ``segmentation.segments``: the segment each node follows most (its
    largest skinning weight; a node without weights, its own segment)."""
    if len(segmentation.influences):
        pick = np.argmax(segmentation.influence_weights, axis=1)
        return segmentation.influences[np.arange(len(pick)), pick]
    return np.asarray(segmentation.node_segment, np.int64)


def node_rotations(transforms: SegmentTransforms, segments: tuple[str, ...], leading: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the rotation of each node's ``leading`` segment (indices into ``segments``)."""
    return transforms.reorder(segments).rotations[leading]


@dataclass(frozen=True, eq=False)
class Correction:
    """What the gate added to the deformer's positions of one frame, per node in the frame of
    its leading segment (:func:`leading_segments`): ``offsets_mm`` (N, 3), and of that the
    volume restoration's skin bulge ``bulge_mm`` (N, 3; zeros when it did not run);
    ``finished``: (share below scaled Jacobian 0.2, magnitude of the soft-tissue volume change)
    of the last frame the finishing pass finished, whose correction this one carries on (what
    a carried frame is held to where the targets were out of the finishing pass's reach)."""

    offsets_mm: np.ndarray
    bulge_mm: np.ndarray
    finished: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "offsets_mm", readonly(self.offsets_mm, np.float64, "offsets_mm"))
        object.__setattr__(self, "bulge_mm", readonly(self.bulge_mm, np.float64, "bulge_mm"))

    @classmethod
    def of(
        cls,
        final_mm: np.ndarray,
        deformed_mm: np.ndarray,
        rotations: np.ndarray,
        finished: tuple[float, float],
        bulge_mm: np.ndarray | None = None,
    ) -> Correction:
        """The correction from ``deformed_mm`` to ``final_mm`` (N, 3), the nodes' segments
        turned by ``rotations`` (N, 3, 3) in that frame; ``finished`` as the attribute;
        ``bulge_mm`` (N, 3) the part of it the volume restoration added (None: none)."""
        local = np.einsum("nji,nj->ni", rotations, final_mm - deformed_mm)  # R^T d per node
        bulge = np.zeros_like(local) if bulge_mm is None else np.einsum("nji,nj->ni", rotations, bulge_mm)
        return cls(local, bulge, (float(finished[0]), float(finished[1])))

    def onto(self, deformed_mm: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """(N, 3) ``deformed_mm`` (N, 3) with the correction added, turned by the nodes'
        segment ``rotations`` (N, 3, 3) of that frame."""
        return deformed_mm + np.einsum("nij,nj->ni", rotations, self.offsets_mm)

    def bulge_onto(self, rotations: np.ndarray) -> np.ndarray:
        """(N, 3) the volume restoration's bulge turned by ``rotations`` (N, 3, 3)."""
        return np.einsum("nij,nj->ni", rotations, self.bulge_mm)
