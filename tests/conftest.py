"""Shared test fixtures: small labelled tet meshes built in code (deterministic)."""

from __future__ import annotations

import numpy as np
import pytest

from iavca import FEModel, NodeSet
from iavca.quality import signed_volumes

# Six tets of a unit cube around its main diagonal; corner k = (k & 1, k >> 1 & 1, k >> 2 & 1).
KUHN = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]])


def block_mesh(n: int = 3, spacing: float = 10.0, jitter: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n x n block of Kuhn-split cubes: (nodes (N, 3), tets (6 n^3, 4)), positively oriented."""
    g = np.arange(n + 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), z.ravel()]).astype(float) * spacing
    if jitter:
        xyz += np.random.default_rng(seed).uniform(-jitter, jitter, xyz.shape) * spacing
    node = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"))
    corners = np.stack([node(i + (c & 1), j + (c >> 1 & 1), k + (c >> 2 & 1)) for c in range(8)], axis=1)
    tets = corners[:, KUHN].reshape(-1, 4)
    neg = signed_volumes(xyz, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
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
