"""Regression against golden reference poses (tests/golden/, regenerated deliberately with
``python tests/golden/make_golden.py``): every built-in deformer on the small female_small
avatar at each case-study pose must stay within 0.01 mm of the stored node positions."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
from make_golden import DEFORMERS, HERE, POSES, compute  # noqa: E402

TOLERANCE_MM = 0.01  # stored in micrometres; BLAS and platform rounding stay far below this


@pytest.fixture(scope="module")
def current():
    return compute()


@pytest.mark.parametrize("deformer", DEFORMERS)
@pytest.mark.parametrize("pose", POSES)
def test_pose_matches_golden(current, deformer, pose):
    with np.load(HERE / "poses_small.npz") as golden:
        reference_mm = golden[f"{deformer}__{pose}"] / 1000.0
    drift = np.abs(current[f"{deformer}/{pose}"] - reference_mm).max()
    assert drift <= TOLERANCE_MM, f"{deformer} {pose}: nodes drifted by up to {drift:.4f} mm from the golden pose"
