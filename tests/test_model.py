import numpy as np
import pytest
from conftest import block_mesh, make_model

from iavca import FEModel, NodeSet
from iavca.errors import ModelError


def test_arrays_are_read_only_and_typed(model):
    for name, dtype in [
        ("nodes_mm", np.float64),
        ("node_ids", np.int64),
        ("tets", np.int64),
        ("element_ids", np.int64),
        ("labels", np.int32),
    ]:
        arr = getattr(model, name)
        assert arr.dtype == dtype
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr.flat[0] = 0
    with pytest.raises(AttributeError):
        model.title = "x"  # frozen


def test_constructor_copies_writable_input():
    xyz, tets = block_mesh(1)
    m = FEModel.from_arrays(xyz, tets)
    xyz[0] = 99.0
    assert m.nodes_mm[0, 0] == 0.0


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda a: a.update(node_ids=np.array([1, 2, 3, 3, 5, 6, 7, 8])),
            "1 duplicate node ids; first: id 3 at indices 2 and 3",
        ),
        (lambda a: a.update(element_ids=np.array([9, 9, 10, 11, 12, 13])), "duplicate element ids; first: id 9"),
        (lambda a: a["tets"].__setitem__((2, 1), 8), "1 elements reference nodes outside 0..7; first: element id 3"),
        (lambda a: a["tets"].__setitem__((0, 0), -1), "reference nodes outside 0..7"),
        (
            lambda a: a["nodes_mm"].__setitem__((4, 2), np.nan),
            "1 nodes have NaN or infinite coordinates; first: node id 5",
        ),
        (lambda a: a["nodes_mm"].__setitem__((1, 0), np.inf), "NaN or infinite"),
        (lambda a: a.update(nodes_mm=np.zeros((8, 2))), "`nodes_mm` must have shape (N, 3), got (8, 2)"),
        (lambda a: a.update(labels=np.ones(5, np.int32)), "len(tets) = 6, but labels has shape (5,)"),
        (lambda a: a.update(node_ids=np.arange(1, 8)), "len(node_ids) = 7, but len(nodes_mm) = 8"),
    ],
)
def test_validation_reports_numbers(change, message):
    xyz, tets = block_mesh(1)
    args = dict(
        nodes_mm=xyz, tets=tets, node_ids=np.arange(1, 9), element_ids=np.arange(1, 7), labels=np.ones(6, np.int32)
    )
    change(args)
    with pytest.raises(ModelError) as err:
        FEModel(**args)
    assert message in str(err.value)


def test_degenerate_elements_are_counted(caplog):
    xyz, tets = block_mesh(1)
    tets = np.vstack([tets, [[0, 1, 2, 2]], [[0, 1, 3, 2]]])  # a repeated node; four coplanar nodes
    with caplog.at_level("WARNING"):
        m = FEModel.from_arrays(xyz, tets)
    assert int(m.degenerate_elements.sum()) == 2
    assert "2 degenerate (zero-volume) tetrahedra, first element id 7" in caplog.text


def test_with_nodes_shares_topology_and_caches(model):
    faces = model.boundary_faces  # fill a topology cache
    moved = model.with_nodes(model.nodes_mm * 2.0)
    assert moved.tets is model.tets and moved.labels is model.labels and moved.node_ids is model.node_ids
    assert moved.boundary_faces is faces
    assert np.allclose(moved.volumes_mm3, 8 * model.volumes_mm3)
    assert moved.source is None
    with pytest.raises(ModelError, match="must have shape"):
        model.with_nodes(model.nodes_mm[:-1])
    bad = model.nodes_mm.copy()
    bad[3] = np.nan
    with pytest.raises(ModelError, match="NaN"):
        model.with_nodes(bad)


def test_boundary_faces_are_the_outer_skin_and_point_outwards():
    n = 3
    m = make_model(n)
    faces = m.boundary_faces
    assert faces.shape == (12 * n * n, 3)  # 6 sides x n^2 squares x 2 triangles
    assert len(m.boundary_nodes) == (n + 1) ** 3 - (n - 1) ** 3
    assert np.array_equal(np.flatnonzero(m.on_boundary), m.boundary_nodes) and not m.on_boundary.flags.writeable
    assert m.with_nodes(m.nodes_mm + 1.0).on_boundary is m.on_boundary  # a topology cache, shared
    p = m.nodes_mm[faces]
    # divergence theorem: the closed outward surface encloses the mesh volume
    enclosed = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0
    assert enclosed == pytest.approx(m.volumes_mm3.sum(), rel=1e-12)
    assert m.volumes_mm3.sum() == pytest.approx(30.0**3)


def test_node_element_adjacency_matches_brute_force(model):
    adj = model.node_elements
    for node in (0, 5, model.n_nodes - 1):
        expected = np.flatnonzero((model.tets == node).any(axis=1))
        assert np.array_equal(adj.of(node), expected)
    assert adj.counts().sum() == 4 * model.n_elements


def test_tissue_groups_partition_elements(model):
    groups = model.tissue_groups
    assert sorted(groups) == [1, 2, 3]
    assert sum(len(g) for g in groups.values()) == model.n_elements
    for label, elems in groups.items():
        assert np.all(model.labels[elems] == label)
        assert np.array_equal(model.tissue_nodes[label], np.unique(model.tets[elems]))
    assert model.label_name(3) == "bone" and model.label_name(9) == "label_9"


def test_node_index_and_node_sets(model):
    assert np.array_equal(model.node_index(model.node_ids[[4, 0, 9]]), [4, 0, 9])
    with pytest.raises(ModelError, match="1 unknown node ids; first: 1"):
        model.node_index(np.array([model.node_ids[0], 1]))
    with pytest.raises(ModelError, match="node set 3"):
        FEModel.from_arrays(*block_mesh(1), node_sets=(NodeSet(3, "x", np.array([0, 8])),))


def test_with_labels_relabels_without_touching_geometry(model):
    relabelled = model.with_labels(np.full(model.n_elements, 7), {7: "all"})
    assert relabelled.label_ids.tolist() == [7]
    assert relabelled.nodes_mm is model.nodes_mm
    assert model.label_ids.tolist() == [1, 2, 3]


def test_present_gives_what_np_unique_gives_for_few_and_many_indices():
    from iavca.mesh.topology import present

    rng = np.random.default_rng(3)
    for count in (0, 5, 50_000):
        indices = rng.integers(0, 10_000, size=(count, 4))
        out = present(indices, 10_000)
        assert out.dtype == np.int64
        np.testing.assert_array_equal(out, np.unique(indices))
