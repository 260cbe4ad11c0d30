"""Shared test fixtures: small labelled tet meshes built in code (deterministic)."""

from __future__ import annotations

import numpy as np
import pytest

from iavca import FEModel, NodeSet
from iavca.examples.grid import kuhn_block

def block_mesh(n: int = 3, spacing: float = 10.0, jitter: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n x n block of Kuhn-split cubes: (nodes (N, 3), tets (6 n^3, 4)), positively oriented."""
    xyz, tets = kuhn_block((n, n, n), spacing)
    if jitter:
        xyz = xyz + np.random.default_rng(seed).uniform(-jitter, jitter, xyz.shape) * spacing
    return xyz, tets


def make_model(n: int = 3, *, jitter: float = 0.0, first_node_id: int = 101, first_element_id: int = 5001) -> FEModel:
    """A labelled block: label 1 'skin' on the outer layer of cubes; inside it, 2 'fat' where
    x is below the middle and 3 'bone' above."""
    xyz, tets = block_mesh(n)
    centre = xyz[tets].mean(axis=1)
    depth = np.minimum(centre.min(axis=1), (n * 10.0) - centre.max(axis=1))
    labels = np.where(depth < 10, 1, np.where(centre[:, 0] < n * 5.0, 2, 3)).astype(np.int32)
    if jitter:
        xyz = block_mesh(n, jitter=jitter)[0]
    return FEModel.from_arrays(
        xyz,
        tets,
        labels,
        node_ids=np.arange(first_node_id, first_node_id + len(xyz)),
        element_ids=np.arange(first_element_id, first_element_id + len(tets)),
        label_names={1: "skin", 2: "fat", 3: "bone"},
        node_sets=(NodeSet(7, "base", np.flatnonzero(xyz[:, 2] == 0)),),
        title="test block",
    )


@pytest.fixture
def model() -> FEModel:
    return make_model(3, jitter=0.1)


@pytest.fixture(scope="session", autouse=True)
def avatar_cache(tmp_path_factory):
    """Made avatars are cached in one temporary directory for the whole session (never in the
    user's cache)."""
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("avatar-cache")
    mp.setenv("IAVCA_CACHE_DIR", str(path))
    yield path
    mp.undo()
