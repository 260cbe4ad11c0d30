"""Authored test motions in any OpenSim model's own coordinates: a sweep of every coordinate
over its range, and a composed walk, squat and arm raise.

They exercise a model's whole range (the fidelity benchmark, ``bench/bench_fidelity.py``) and
give each model family a short motion to drive an avatar with (tests). The composed motion is
written with the template's names and signs (hip, knee and lumbar flexion as in Hamner 2010:
knee flexion negative) and converted per model: a knee whose range reaches past +90 deg flexes
positive (Rajagopal, LaiUhlrich, Pose2Sim), Pose2Sim's lumbar coordinates have their own names;
every value is added to the model's default and kept inside its range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

#: Other names of the template's coordinates in the families' models.
ALIASES = {
    "lumbar_extension": ("L5_S1_Flex_Ext",),
    "lumbar_bending": ("L5_S1_Lat_Bending",),
    "lumbar_rotation": ("L5_S1_axial_rotation",),
    "neck_extension": ("neck_flexion",),
}

#: Key poses of the composed motion (deg, template names and signs, changes from the defaults;
#: both sides where a name has no side): a walking stride (the left leg in anti-phase), a
#: squat (knees 110, hips 100, ankles 30 deg, after Hemmerich et al. 2006) and both arms raised
#: forward and sideways overhead.
KEYS: tuple[tuple[str, Mapping[str, float]], ...] = (
    ("stand", {}),
    (
        "stride",
        {
            "hip_flexion_r": 25,
            "knee_angle_r": -15,
            "ankle_angle_r": 5,
            "hip_flexion_l": -10,
            "knee_angle_l": -40,
            "ankle_angle_l": -15,
            "arm_flex_r": -15,
            "arm_flex_l": 15,
            "elbow_flex_r": 20,
            "elbow_flex_l": 30,
            "lumbar_rotation": 5,
            "pelvis_rotation": -5,
        },
    ),
    (
        "squat",
        {
            "hip_flexion": 100,
            "knee_angle": -110,
            "ankle_angle": 30,
            "lumbar_extension": -25,
            "arm_flex": 80,
            "elbow_flex": 10,
            "pelvis_tilt": -10,
        },
    ),
    (
        "arms raised",
        {
            "arm_flex": 150,
            "arm_add": -60,
            "arm_rot": 30,
            "elbow_flex": 30,
            "pro_sup": 60,
            "wrist_flex": 20,
            "lumbar_extension": 10,
            "lumbar_bending": 8,
            "neck_extension": 15,
        },
    ),
    ("stand", {}),
)


def _model_name(skeleton, name: str) -> str | None:
    for candidate in (name, *ALIASES.get(name, ())):
        if candidate in skeleton.coordinates:
            return candidate
    return None


def _flexes_positive(skeleton, knee: str) -> bool:
    return skeleton.coordinates[knee].range[1] > math.radians(90)


def key_values(skeleton, key: Mapping[str, float]) -> dict[str, float]:
    """One key pose in the model's coordinates (SI): each named change converted and added to
    the default, inside the range; coordinates the model lacks are left out."""
    out = {}
    for generic, change_deg in key.items():
        names = [generic] if generic[-2:] in ("_r", "_l") else [generic, f"{generic}_r", f"{generic}_l"]
        for name in names:
            model_name = _model_name(skeleton, name)
            if model_name is None:
                continue
            info = skeleton.coordinates[model_name]
            if info.locked or info.dependent:
                continue
            change = math.radians(change_deg) if info.rotational else change_deg
            if model_name.startswith("knee_angle") and _flexes_positive(skeleton, model_name):
                change = -change
            low, high = info.range
            out[model_name] = min(max(info.default + change, low), high)
    return out


def composed_motion(skeleton, n_frames: int = 40) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(times s, coordinate -> values (SI) per frame) of :data:`KEYS` blended one after the other
    (raised cosine between keys), over ``n_frames`` frames at 30 Hz."""
    keys = [key_values(skeleton, k) for _, k in KEYS]
    names = sorted(set().union(*keys))
    default = {n: skeleton.coordinates[n].default for n in names}
    u = np.linspace(0.0, len(keys) - 1, n_frames)
    lower = np.minimum(u.astype(int), len(keys) - 2)
    w = 0.5 - 0.5 * np.cos(np.pi * (u - lower))
    values = {}
    for n in names:
        at = np.array([k.get(n, default[n]) for k in keys])
        values[n] = (1 - w) * at[lower] + w * at[lower + 1]
    return np.arange(n_frames) / 30.0, values


#: Sweeps of a wider range stop here (rad): LaiUhlrich 2022 gives its arm and pelvis rotations
#: +-10 and +-100 rad, i.e. no bound.
SWEEP_LIMIT_RAD = math.pi


def coordinate_sweeps(skeleton, steps: int = 7) -> list[tuple[str, float]]:
    """Every free rotational coordinate at ``steps`` values evenly across its full range (at
    most +-180 deg), the others at their defaults: (coordinate, value SI) per frame."""
    out = []
    for name, info in skeleton.coordinates.items():
        if not info.rotational or info.locked or info.dependent:
            continue
        low, high = max(info.range[0], -SWEEP_LIMIT_RAD), min(info.range[1], SWEEP_LIMIT_RAD)
        out.extend((name, float(v)) for v in np.linspace(low, high, steps))
    return out
