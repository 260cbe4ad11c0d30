"""Skinning, then an as-rigid-as-possible relaxation of the soft tissue (``dqs+arap``).

Skinning blends two rigid motions across a joint's transition region. At deep flexion
(sitting, squatting) that squeezes the tissue inside the bend: under DQS the pelvis band of
male_average squatting loses 15 % of its volume and ~3,000 of its elements invert. An
as-rigid-as-possible (ARAP) relaxation (Sorkine & Alexa 2007, with libigl's per-element
energy for tetrahedra) moves every soft-tissue node, skin included, to where each
element is as close as it can be to a rotation of its rest shape, with every bone node held
where its segment puts it: the tissue in the bend spreads out instead of collapsing.

libigl (``libigl`` on PyPI, MPL-2.0) does the work: :func:`igl.arap_precomputation` once per
avatar in ``fit`` (the Laplacian with the bone nodes as fixed values, factorized),
:func:`igl.arap_solve` per frame (``iterations`` local/global steps, started from the DQS
positions). A rigid motion of the whole body is a fixed point (to ~1e-5 mm: libigl fits the
rotations in single precision); the bone nodes are exactly DQS's, so bones stay rigid.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from iavca.deform import DeformerError

from .skinning import DQS

log = logging.getLogger(__name__)


class DQSARAP(DQS):
    """Dual-quaternion skinning, then ARAP relaxation of every element that has a soft-tissue
    node, the bone nodes fixed.

    :param iterations: local/global ARAP steps per frame (40: at 20 the volume of a squat's
        pelvis band was still falling; 40 and 100 differ by 0.1 % of the soft volume).
    """

    def __init__(self, *, iterations: int = 40) -> None:
        if not isinstance(iterations, int) or isinstance(iterations, bool) or iterations < 1:
            raise DeformerError(f"`iterations` must be a positive integer, got {iterations!r}")
        self.iterations = iterations

    def _fit(self, rest, segmentation, rig) -> None:
        import igl

        super()._fit(rest, segmentation, rig)
        bone = np.asarray(segmentation.node_is_bone)
        tets = np.asarray(rest.tets, np.int64)
        soft = ~np.all(bone[tets], axis=1)
        domain = np.unique(tets[soft])
        fixed = domain[bone[domain]]
        if domain.size and not fixed.size:
            raise DeformerError("dqs+arap needs bone nodes to hold the soft tissue; this segmentation has none among its soft elements")
        local = np.full(rest.n_nodes, -1, np.int64)
        local[domain] = np.arange(domain.size)
        centre = rest.nodes_mm[domain].mean(axis=0)  # solved about the domain's centroid: smaller numbers, smaller rounding
        start = time.perf_counter()
        data = igl.ARAPData()
        data.energy = igl.ARAP_ENERGY_TYPE_ELEMENTS
        data.max_iter = self.iterations
        igl.arap_precomputation(np.ascontiguousarray(rest.nodes_mm[domain] - centre, np.float64), np.ascontiguousarray(local[tets[soft]]), 3,
                                np.ascontiguousarray(local[fixed], np.int32), data)
        log.info("ARAP over %d elements, %d nodes (%d bone nodes fixed) factorized in %.1f s", int(soft.sum()), domain.size, fixed.size,
                 time.perf_counter() - start)
        self.domain_, self.fixed_, self.arap_, self.centre_ = domain, fixed, data, centre

    def _deform(self, transforms) -> np.ndarray:
        import igl

        skinned = super()._deform(transforms)
        if not self.domain_.size:
            return skinned
        out = skinned.copy()
        c = self.centre_
        out[self.domain_] = c + igl.arap_solve(np.ascontiguousarray(skinned[self.fixed_] - c), self.arap_, np.ascontiguousarray(skinned[self.domain_] - c))
        return out
