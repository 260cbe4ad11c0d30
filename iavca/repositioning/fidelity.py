"""Kinematic fidelity: how closely the posed avatar's bones follow the user's OpenSim model.

Measured on the posed mesh itself, after the deformer and the quality gate: each segment's
rigid motion from rest is fitted to its bone nodes (Kabsch; bones are rigid, so the fit is
exact to rounding), and for every pair the driver compares (:class:`~iavca.skeleton.drive.Pair`)
the segment's rotation relative to its parent is set against the rotation the user's model
gives its body relative to that body's parent (both as changes from the registered rest pose).
The angle between the two is the figure; with it, the distance between the avatar's posed
joint centre and the user's, registered onto the avatar (scale and offset, see
:class:`~iavca.skeleton.drive.Registration`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Fidelity:
    """One frame: the worst rotation error (deg) over the compared bodies and which body, the
    worst joint-centre distance (mm) and which body, and every body's rotation error (deg) and
    joint-centre distance (mm)."""

    worst_deg: float
    worst_body: str
    centre_mm: float
    centre_body: str
    body_deg: Mapping[str, float]
    body_centre_mm: Mapping[str, float]

    def to_dict(self) -> dict:
        return {
            "fidelity_deg": self.worst_deg,
            "fidelity_body": self.worst_body,
            "joint_centre_mm": self.centre_mm,
            "joint_centre_body": self.centre_body,
            "fidelity_body_deg": dict(self.body_deg),
            "joint_centre_body_mm": dict(self.body_centre_mm),
        }


@dataclass(frozen=True, eq=False)
class BoneFits:
    """Per segment (``segments``) the indices of its bone nodes and their rest positions
    centred on their mean (mm), to fit each segment's rigid motion in a posed mesh."""

    segments: tuple[str, ...]
    nodes: tuple[np.ndarray, ...]
    centred_mm: tuple[np.ndarray, ...]
    mean_mm: np.ndarray

    @classmethod
    def fit(cls, rest_nodes_mm: np.ndarray, segmentation) -> BoneFits:
        """From the rest mesh's nodes (N, 3) mm and its :class:`~iavca.anatomy.segmentation.Segmentation`;
        a segment without three bone nodes is fitted on all of its nodes."""
        idx, centred, means = [], [], []
        for k, _ in enumerate(segmentation.segments):
            own = segmentation.node_segment == k
            nodes = np.flatnonzero(own & segmentation.node_is_bone)
            if nodes.size < 3:
                nodes = np.flatnonzero(own)
            x = rest_nodes_mm[nodes]
            mean = x.mean(axis=0) if nodes.size else np.zeros(3)
            idx.append(nodes)
            centred.append(x - mean)
            means.append(mean)
        return cls(tuple(segmentation.segments), tuple(idx), tuple(centred), np.array(means))

    def motions(self, nodes_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, 3, 3) rotations and (S, 3) translations (mm) taking each rest segment to its
        posed bone nodes (least squares, proper rotations)."""
        s = len(self.segments)
        rot = np.broadcast_to(np.eye(3), (s, 3, 3)).copy()
        trans = np.zeros((s, 3))
        for k in range(s):
            if self.nodes[k].size < 3:
                continue
            y = nodes_mm[self.nodes[k]]
            mean = y.mean(axis=0)
            u, _, vt = np.linalg.svd(self.centred_mm[k].T @ (y - mean))
            d = np.sign(np.linalg.det(vt.T @ u.T))
            rot[k] = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
            trans[k] = mean - rot[k] @ self.mean_mm[k]
        return rot, trans


def measure(fits: BoneFits, driver, driven, nodes_mm: np.ndarray) -> Fidelity:
    """:class:`Fidelity` of a posed mesh ``nodes_mm`` (N, 3) against ``driven`` (the
    :class:`~iavca.skeleton.drive.DrivenPose` that ``driver``, a
    :class:`~iavca.skeleton.drive.UserDriver`, made for it)."""
    rot, trans = fits.motions(nodes_mm)
    index = {s: k for k, s in enumerate(fits.segments)}
    errors, distances = {}, {}
    for k, pair in enumerate(driver.pairs):
        child = rot[index[pair.child]]
        parent = np.eye(3) if pair.parent is None else rot[index[pair.parent]]
        errors[pair.body] = float(np.degrees(Rotation.from_matrix(driven.expected[k].T @ parent.T @ child).magnitude()))
        at = index[pair.at]
        centre = rot[at] @ driver.rest_centres_mm[pair.at] + trans[at]
        distances[pair.body] = float(np.linalg.norm(centre - driven.user_centres_mm[k]))
    worst = max(errors, key=errors.get)
    far = max(distances, key=distances.get)
    return Fidelity(errors[worst], worst, distances[far], far, errors, distances)
