"""The rest-pose coordinates of an avatar, estimated from its joint centres.

The template stands with straight legs and arms hanging; an avatar's rest pose may differ (the
MakeHuman bodies stand in an A pose: arms abducted about 45 deg, feet apart). The segment
directions between the avatar's joint centres give the sagittal and frontal angles of the
hips, knees, ankles, shoulders and elbows (avatar frame: x the subject's left, y up, z
anterior; the template's sign conventions).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _angle(a: float, b: float) -> float:
    return float(np.degrees(np.arctan2(a, b)))


def estimate_rest_pose(centres_mm: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Template coordinates (degrees) that point the limbs as the avatar's joint centres do."""
    c = {k: np.asarray(v, float) for k, v in centres_mm.items()}
    pose: dict[str, float] = {}
    for side, medial in (("r", 1.0), ("l", -1.0)):
        femur = c[f"knee_{side}"] - c[f"hip_{side}"]
        tibia = c[f"ankle_{side}"] - c[f"knee_{side}"]
        pose[f"hip_flexion_{side}"] = _angle(femur[2], -femur[1])
        pose[f"hip_adduction_{side}"] = _angle(medial * femur[0], -femur[1])
        pose[f"knee_angle_{side}"] = _angle(tibia[2], -tibia[1]) - pose[f"hip_flexion_{side}"]
        humerus = c[f"elbow_{side}"] - c[f"shoulder_{side}"]
        forearm = c[f"wrist_{side}"] - c[f"elbow_{side}"]
        pose[f"arm_flex_{side}"] = _angle(humerus[2], -humerus[1])
        pose[f"arm_add_{side}"] = _angle(medial * humerus[0], -humerus[1])
        cos = np.dot(humerus, forearm) / (np.linalg.norm(humerus) * np.linalg.norm(forearm))
        pose[f"elbow_flex_{side}"] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return pose
