"""Skinning deformers: every node moves by a blend of its (at most two) segments' transforms."""

from __future__ import annotations

import numpy as np

from iavca.deform import DeformerBase
from iavca.skinning import dqs, lbs


class LBS(DeformerBase):
    """Linear blend skinning of every node (the report's Eq. 4, two bones per joint).

    Weights come from the normalised position between the lower and upper bounds of each
    transition region; nodes outside regions (and all bone nodes) follow one segment rigidly.
    """

    _blend = staticmethod(lbs)

    def _fit(self, rest, segmentation, rig) -> None:
        self.segments_, self.weights_ = segmentation.skinning_weights(rest.nodes_mm)
        blended = self.weights_[:, 1] > 0
        self.blended_ = np.flatnonzero(blended)
        self.rigid_ = np.flatnonzero(~blended)

    def _deform(self, transforms) -> np.ndarray:
        xyz = self.rest_.nodes_mm
        out = np.empty_like(xyz)
        out[self.rigid_] = transforms.apply(self.segments_[self.rigid_, 0], xyz[self.rigid_])
        b = self.blended_
        out[b] = self._blend(xyz[b], self.segments_[b], self.weights_[b], transforms)
        return out


class DQS(LBS):
    """Dual-quaternion skinning of every node, with the same weights as :class:`LBS`.

    It blends rigid motions rather than matrices, so it avoids the volume loss (collapse)
    of LBS at large joint angles.
    """

    _blend = staticmethod(dqs)
