"""What the quality gate's steps pass each other: a posed :class:`Frame`, and a step's
:class:`StepResult`; :class:`Laps` times them."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..mesh.overlap import Overlap
from ..skeleton.transforms import SegmentTransforms
from .pose_quality import PoseShapes
from .volume import ZoneChange


@dataclass(frozen=True, eq=False)
class Frame:
    """One posed frame: node positions (N, 3) mm, their element shapes (scaled Jacobians and
    rigid deviations, :class:`PoseShapes`) and the segment transforms it was posed with; its
    self-overlap (:class:`~iavca.mesh.overlap.Overlap`) where a step has counted it."""

    nodes_mm: np.ndarray
    shapes: PoseShapes
    transforms: SegmentTransforms
    overlap: Overlap | None = None

    @property
    def scaled_jacobians(self) -> np.ndarray:
        """(M,) the elements' scaled Jacobians."""
        return self.shapes.scaled_jacobians


@dataclass(frozen=True, eq=False)
class StepResult:
    """What one step of the gate made of a frame: the frame after it (the frame it was given
    when its result was not kept), whether it was kept, and, for the volume restoration, what
    it did per transition region."""

    frame: Frame
    kept: bool
    zones: tuple[ZoneChange, ...] = ()


class Laps:
    """Seconds per named step, each from the end of the step before (or from :meth:`restart`):
    ``laps("relax")`` after the relaxation, ``laps.seconds`` the record."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.restart()

    def restart(self) -> None:
        """The next step starts now."""
        self._clock = time.perf_counter()

    def __call__(self, step: str) -> None:
        """``step`` ended now (a step run twice adds up)."""
        now = time.perf_counter()
        self.seconds[step] = self.seconds.get(step, 0.0) + now - self._clock
        self._clock = now
