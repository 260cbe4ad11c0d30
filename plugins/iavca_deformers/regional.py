"""Thin-plate-spline morphing of joint transition regions from landmarks whose motion is known.

For each transition region, the *unknown* nodes (those the method interpolates) get their
positions from a TPS (the report's Eq. 1-3) fitted on *landmarks*: known nodes around them
(bone nodes, moved rigidly; skin or rigid soft-tissue nodes, moved by skinning). Everything
that depends on the rest pose only is computed in ``fit``: the landmark sets, the LU
factorization of each region's system and the kernel block ``[A' B']`` of its unknown nodes.
A frame then costs one skinning pass, one back-substitution and one matrix product per region.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from iavca.deform import DeformerBase, DeformerError
from iavca.rbf import ThinPlateSpline
from iavca.skinning import dqs, lbs

log = logging.getLogger(__name__)

_SKINNING = {"lbs": lbs, "dqs": dqs}


@dataclass(frozen=True, eq=False)
class RegionSpline:
    """The fitted state of one region: node indices and the factorized spline."""

    name: str
    unknown: np.ndarray  # (u,) node indices interpolated
    landmarks: np.ndarray  # (n,) node indices of the known nodes used as centres
    spline: ThinPlateSpline
    block: np.ndarray  # (u, n + 4) kernel block of the unknown nodes


def voxel_subsample(points: np.ndarray, limit: int) -> np.ndarray:
    """Indices (ascending) of at most ``limit`` of ``points``, one per voxel of a grid made
    coarser until it fits; the lowest index in each voxel is kept (deterministic)."""
    n = len(points)
    if n <= limit:
        return np.arange(n)
    extent = np.maximum(np.ptp(points, axis=0), 1e-9)
    size = float(np.prod(extent) / limit) ** (1 / 3)
    lo = points.min(axis=0)
    while True:
        keys = np.floor((points - lo) / size).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        if len(first) <= limit:
            return np.sort(first)
        size *= 1.2


class RegionalTPS(DeformerBase):
    """Base of ``rbf`` and ``lbs+rbf``: subclasses say which region nodes are unknown.

    :param smoothing: the TPS smoothing ``alpha`` of Eq. 2 (0 = interpolation, as in the report).
    :param margin_mm: known nodes closer than this to a region's unknown nodes are landmark
        candidates.
    :param max_landmarks: at most this many landmarks per region; the known nodes that share
        an element with an unknown node are always kept (up to this limit), the rest are
        thinned on a voxel grid.
    :param skinning: ``"lbs"`` or ``"dqs"``: how known soft-tissue nodes in a region move.
    """

    def __init__(self, *, smoothing: float = 0.0, margin_mm: float = 40.0, max_landmarks: int = 2000, skinning: str = "lbs") -> None:
        if skinning not in _SKINNING:
            raise DeformerError(f"`skinning` must be one of {', '.join(_SKINNING)}, got {skinning!r}")
        if max_landmarks < 4:
            raise DeformerError(f"`max_landmarks` must be at least 4, got {max_landmarks}")
        self.smoothing = smoothing
        self.margin_mm = margin_mm
        self.max_landmarks = max_landmarks
        self.skinning = skinning

    def _unknown(self, rest, segmentation) -> np.ndarray:
        """(N,) bool: nodes this method interpolates (all inside transition regions)."""
        raise NotImplementedError

    def _fit(self, rest, segmentation, rig) -> None:
        xyz = rest.nodes_mm
        self.segments_, self.weights_ = segmentation.skinning_weights(xyz)
        unknown = self._unknown(rest, segmentation)
        self.known_ = np.flatnonzero(~unknown)
        fits = []
        for k, region in enumerate(segmentation.regions):
            u = np.flatnonzero(unknown & (segmentation.node_region == k))
            if not u.size:
                continue
            landmarks = self._landmarks(rest, unknown, u)
            spline = ThinPlateSpline(xyz[landmarks], self.smoothing)
            fits.append(RegionSpline(region.name, u, landmarks, spline, spline.kernel_block(xyz[u])))
            log.debug("region %s: %d unknown nodes, %d landmarks", region.name, len(u), len(landmarks))
        self.regions_ = tuple(fits)

    def _landmarks(self, rest, unknown: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Known nodes within ``margin_mm`` of the unknown nodes ``u``: all of those that share
        an element with one of ``u`` (thinned only if they alone exceed the limit), plus the
        others thinned on a voxel grid up to ``max_landmarks``."""
        xyz = rest.nodes_mm
        lo, hi = xyz[u].min(axis=0) - self.margin_mm, xyz[u].max(axis=0) + self.margin_mm
        box = self.known_[np.all((xyz[self.known_] >= lo) & (xyz[self.known_] <= hi), axis=1)]
        dist, _ = cKDTree(xyz[u]).query(xyz[box], distance_upper_bound=self.margin_mm)
        candidates = box[np.isfinite(dist)]
        in_u = np.zeros(rest.n_nodes, bool)
        in_u[u] = True
        mixed = rest.tets[in_u[rest.tets].any(axis=1)].ravel()
        touching = np.unique(mixed[~unknown[mixed]])
        touching = touching[voxel_subsample(xyz[touching], self.max_landmarks)]
        others = np.setdiff1d(candidates, touching)
        room = self.max_landmarks - len(touching)
        extra = others[voxel_subsample(xyz[others], room)] if room > 0 and others.size else np.zeros(0, np.int64)
        return np.union1d(touching, extra)

    def _deform(self, transforms) -> np.ndarray:
        xyz = self.rest_.nodes_mm
        out = xyz.copy()
        k = self.known_
        out[k] = _SKINNING[self.skinning](xyz[k], self.segments_[k], self.weights_[k], transforms)
        for r in self.regions_:
            displacement = out[r.landmarks] - xyz[r.landmarks]
            out[r.unknown] = xyz[r.unknown] + r.block @ r.spline.coefficients(displacement)
        return out


class RBF(RegionalTPS):
    """The report's RBF morphing alone: every soft-tissue node of a transition region
    (skin included) is interpolated from the rigidly moving bone and soft-tissue nodes."""

    def _unknown(self, rest, segmentation) -> np.ndarray:
        return segmentation.node_region >= 0


class LBSRBF(RegionalTPS):
    """The report's hybrid (the default): the skin by skinning (LBS), bones rigid, and the
    interior soft tissue of each transition region by TPS from the skin and bone landmarks."""

    def _unknown(self, rest, segmentation) -> np.ndarray:
        skin = np.zeros(rest.n_nodes, bool)
        skin[rest.boundary_nodes] = True
        return (segmentation.node_region >= 0) & ~skin
