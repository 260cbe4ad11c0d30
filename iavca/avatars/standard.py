"""Build the standard anatomy: the one labelled tet mesh every avatar is individualized from.

Maintainers run this (``iavca avatar build-standard``) when the anatomy changes; users never
do: the result ships as package data (:mod:`.store`). It needs the optional ``mesher`` extra
(TetGen, AGPL-3.0, and Gmsh, GPL-2.0-or-later, imported here only; pyacvd; pyvista).

Steps, each a function below:

1. the standard body: MakeHuman's base mesh (every macro at 0.5, soles at y = 0), its skin
   repaired of self-intersections, its joint centres and rig bone heads;
2. the anatomy placed from those joints and fitted inside the skin (:mod:`.anatomy`);
3. one TetGen run over the skin, every structure surface and the joint centres (inserted as
   mesh nodes: the report's joint-centre nodes), with a region seed per structure;
4. the flat tets TetGen leaves on the skin with two faces on it removed (:mod:`.caps`: no node
   move can mend them; the skin edge between their faces is flipped);
5. rounds of sliver removal (``improve_rounds``), each: Gmsh's edge and face swaps inside every
   mesher region, their surfaces fixed (:mod:`.swaps`; where ``swap_iterations`` > 0), then
   the labelling (the mediastinum and the resolution's other ``labels_only`` tissues as
   regions, no surface; the soft tissue split by depth into skin, subcutaneous fat and muscle,
   ``tissues.toml``) and quality-constrained node moves (:mod:`iavca.mesh.smoothing`): free nodes
   anywhere, interface nodes along their interface, the MakeHuman skin vertices never (a
   clustered skin's vertices slide along it too: they are embedded in the MakeHuman skin
   afterwards);
6. the elements still below ``needle_altitude_mm`` or ``needle_dihedral_deg`` (an explicit
   solver's time step) lose a short edge (:mod:`iavca.mesh.collapse`) where that keeps every
   surface and the mesh valid.

The ``standard`` resolution meshes a skin of 40,000 evenly clustered vertices (MakeHuman's own
13,380 have edges down to 0.3 mm at the eyelids, lips, ears and finger webs, and TetGen split
the skin further there: 34,433 elements below 0.5 mm altitude); the ``small`` one uses a
decimated, relaxed skin of a few thousand vertices. Either skin is embedded in the MakeHuman
skin afterwards, for the individualization.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import OptionalDependencyError
from ..mesh.collapse import collapse_needles
from ..mesh.model import FEModel, outer_faces
from ..mesh.quality import assess
from ..mesh.smoothing import improve_quality, interface_normals
from . import anatomy
from .bodies import BodySpec, BodySurface, joint_centres
from .caps import drop_caps
from .makehuman import DM_TO_MM, MacroParameters, MakeHumanAssets
from .resolutions import Resolution, resolution, resolutions  # noqa: F401 - re-exported for the build commands
from .store import data_path, joint_node_sets, save
from .surface import polydata, repair
from .swaps import swap_improve
from .tissues import DEPTH_SPLIT_LABELS, label_ids, labels_only_tissues, tissue_table

log = logging.getLogger(__name__)

SOFT_LABEL = DEPTH_SPLIT_LABELS[-1]  # Muscle: TetGen's soft-tissue region before the depth split


@dataclass(frozen=True, eq=False)
class StandardBody:
    """The body the standard anatomy is built in (mm, avatar frame)."""

    surface: BodySurface
    joints_mm: dict[str, np.ndarray]
    heads_mm: dict[str, np.ndarray]


def standard_body(assets: MakeHumanAssets | None = None) -> StandardBody:
    """MakeHuman's base body (all macros 0.5), skin repaired, soles at y = 0."""
    assets = assets or MakeHumanAssets()
    macro = MacroParameters()
    all_mm = assets.blend(macro) * DM_TO_MM
    all_mm[:, 1] -= all_mm[: assets.n_skin, 1].min()
    skin, moved = repair(all_mm[: assets.n_skin], assets.skin_triangles)
    log.info("standard skin: %d vertices moved to remove self-intersections", moved)
    all_mm[: assets.n_skin] = skin
    spec = BodySpec(sex=0.5, age_years=25.0, height_m=1.75, mass_kg=75.0)  # nominal; the shape is the base mesh
    surface = BodySurface(spec, macro, skin, assets.skin_triangles, all_mm, float(np.ptp(skin[:, 1])))
    return StandardBody(surface, joint_centres(surface, assets), assets.bone_heads_mm(all_mm / DM_TO_MM))


def coarse_skin(
    vertices: np.ndarray, triangles: np.ndarray, n: int, *, relax_iterations: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """A skin of about ``n`` vertices on the given one: quadric decimation (VTK, topology kept),
    then tangential relaxation towards each vertex's neighbour centroid with projection back
    onto the original skin (more even triangles), then :func:`.surface.repair`."""
    from scipy.sparse import coo_matrix

    original = polydata(vertices, triangles)
    decimated = original.decimate(1.0 - n / len(vertices), volume_preservation=True)
    v = np.asarray(decimated.points, float).copy()
    f = np.asarray(decimated.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    rows, cols = f[:, [0, 1, 2, 1, 2, 0]].ravel(), f[:, [1, 2, 0, 0, 1, 2]].ravel()
    adjacency = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(v), len(v))).tocsr()
    adjacency.data[:] = 1.0
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    for _ in range(relax_iterations):
        normals = polydata(v, f).compute_normals(point_normals=True, cell_normals=False, auto_orient_normals=False)[
            "Normals"
        ]
        step = (adjacency @ v) / degree[:, None] - v
        step -= np.einsum("ij,ij->i", step, normals)[:, None] * normals
        v = original.find_closest_cell(v + 0.5 * step, return_closest_point=True)[1]
    v, moved = repair(v, f, radius_mm=15.0)
    log.info("coarse skin: %d vertices, %d triangles (%d moved to remove self-intersections)", len(v), len(f), moved)
    return v, f


def even_skin(
    vertices: np.ndarray, triangles: np.ndarray, n: int, *, subdivisions: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """A skin of ``n`` evenly spread vertices on the given one (more than it has): the surface
    subdivided ``subdivisions`` times, its vertices clustered into ``n`` Voronoi cells of about
    equal area (pyacvd's ACVD) and the cells' dual mesh taken, then :func:`.surface.repair`.

    MakeHuman's skin has 72 edges below 0.5 mm (eyelids, lips, ears, finger webs): any tet on
    such an edge has an altitude below it. 40,000 clustered vertices give edges of 2.3-10 mm
    (median 6.9) and triangles whose smallest altitude is 1.8 mm.
    """
    try:
        import pyacvd
    except ImportError as exc:
        raise OptionalDependencyError("pyacvd", "an even standard skin", "mesher") from exc
    clustering = pyacvd.Clustering(polydata(vertices, triangles))
    clustering.subdivide(subdivisions)
    clustering.cluster(n)
    mesh = clustering.create_mesh()
    v = np.asarray(mesh.points, float)
    f = np.asarray(mesh.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    v, moved = repair(v, f)
    log.info("even skin: %d vertices, %d triangles (%d moved to remove self-intersections)", len(v), len(f), moved)
    return v, f


def _skin_embedding(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(triangle index (P,), barycentric weights (P, 3)) of each point's closest point on the skin."""
    cells, closest = polydata(vertices, triangles).find_closest_cell(points, return_closest_point=True)
    a, b, c = (vertices[triangles[cells, k]] for k in range(3))
    v0, v1, v2 = b - a, c - a, closest - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.column_stack([1.0 - w1 - w2, w1, w2]), 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return cells.astype(np.int64), bary


def _inside_point(
    skin_v: np.ndarray, skin_f: np.ndarray, structures: list[anatomy.Structure], near: np.ndarray
) -> np.ndarray:
    """A point at least 4 mm inside the skin, outside every structure, close to ``near``."""
    import pyvista as pv

    rng = np.random.default_rng(0)
    trial = near + rng.normal(scale=25.0, size=(4000, 3))
    depth = pv.PolyData(trial).compute_implicit_distance(polydata(skin_v, skin_f))["implicit_distance"]
    ok = depth < -4.0
    for s in structures:
        ok &= ~s.shape.contains(trial)
    if not ok.any():
        raise anatomy.AnatomyError("no soft-tissue point found to seed the mesher's soft-tissue region")
    return trial[np.flatnonzero(ok)[np.argmin(np.linalg.norm(trial[ok] - near, axis=1))]]


def tetrahedralize(skin_v, skin_f, fitted, joints_mm: dict[str, np.ndarray], res: Resolution):
    """TetGen over skin, structure surfaces and joint centres; returns (nodes, tets, labels).

    The skin vertices are the first nodes and the joint centres follow them, in ``joints_mm``
    order, unchanged.
    """
    try:
        import tetgen
    except ImportError as exc:
        raise OptionalDependencyError("tetgen", "building the standard anatomy", "mesher") from exc
    ids = label_ids()
    structures = [s for s, _, _ in fitted]
    points = [skin_v, np.array(list(joints_mm.values()))]
    faces = [skin_f]
    offset = len(skin_v) + len(joints_mm)
    for _, v, f in fitted:
        points.append(v)
        faces.append(f + offset)
        offset += len(v)
    gen = tetgen.TetGen(np.vstack(points), np.vstack(faces).astype(np.int32))
    for s in structures:
        children = [c for c in structures if c.parent == s.name]
        gen.add_region(ids[s.name], s.seed(children).tolist(), 0.0)
    thigh = 0.5 * (joints_mm["hip_l"] + joints_mm["knee_l"]) + np.array([40.0, 0.0, 0.0])
    gen.add_region(SOFT_LABEL, _inside_point(skin_v, skin_f, structures, thigh).tolist(), 0.0)
    switches = f"pQq{res.radius_edge:g}/{res.min_dihedral_deg:g}Aa{res.max_volume_mm3:g}"
    start = time.perf_counter()
    nodes, tets, attrib, _ = gen.tetrahedralize(switches=switches)
    labels = np.rint(np.asarray(attrib).ravel()).astype(np.int32)
    log.info("TetGen %s: %d nodes, %d tets in %.1f s", switches, len(nodes), len(tets), time.perf_counter() - start)
    n_fixed = len(skin_v) + len(joints_mm)
    expected = np.vstack(points[:2])
    differ = (
        np.flatnonzero(np.any(nodes[:n_fixed] != expected, axis=1)) if len(nodes) >= n_fixed else np.arange(n_fixed)
    )
    if differ.size:
        names = list(joints_mm)
        first = int(differ[0])
        what = (
            f"skin vertex {first}"
            if first < len(skin_v)
            else f"joint centre {names[first - len(skin_v)]} {np.round(expected[first], 1).tolist()} mm"
        )
        raise anatomy.AnatomyError(
            "TetGen did not keep the skin vertices and joint centres "
            f"as its first nodes ({differ.size} moved or dropped, "
            f"first {what}: outside the skin?)"
        )
    unknown = sorted(set(np.unique(labels).tolist()) - set(ids.values()))
    if unknown:
        raise anatomy.AnatomyError(f"TetGen left regions without a seed (attributes {unknown})")
    return nodes, tets.astype(np.int64), labels


def _joints_inside(
    joints_mm: dict[str, np.ndarray], skin_v: np.ndarray, skin_f: np.ndarray, depth_mm: float = 3.0
) -> dict[str, np.ndarray]:
    """The joint centres at least ``depth_mm`` inside the skin (they become mesh nodes); a
    coarse skin can leave one outside (the subtalar centres, near the heel), which then gets
    its nearest node as joint-centre node."""
    import pyvista as pv

    names = list(joints_mm)
    depth = pv.PolyData(np.array([joints_mm[n] for n in names])).compute_implicit_distance(polydata(skin_v, skin_f))[
        "implicit_distance"
    ]
    for name, d in zip(names, depth):
        if d > -depth_mm:
            log.warning(
                "joint centre %s is %.1f mm %s the skin: its joint-centre node is the nearest node",
                name,
                abs(d),
                "outside" if d > 0 else "inside",
            )
    return {n: joints_mm[n] for n, d in zip(names, depth) if d <= -depth_mm}


def split_soft_tissue(model: FEModel, fat_depth_mm: float) -> np.ndarray:
    """Labels with the soft tissue split: elements with a face on the skin are Skin (1), the
    rest within ``fat_depth_mm`` of the skin (centroid to nearest skin node) Subcutaneous_fat
    (2), deeper ones Muscle (3)."""
    labels = model.labels.copy()
    soft = labels == SOFT_LABEL
    centroids = model.nodes_mm[model.tets].mean(axis=1)
    depth, _ = cKDTree(model.nodes_mm[model.boundary_nodes]).query(centroids[soft])
    fat = np.flatnonzero(soft)[depth < fat_depth_mm]
    labels[fat] = 2
    faces_on_skin = np.zeros(model.n_elements, bool)
    faces_on_skin[np.sum(model.on_boundary[model.tets], axis=1) >= 3] = True
    labels[soft & faces_on_skin] = 1
    return labels


def _labelled(
    nodes: np.ndarray, tets: np.ndarray, regions: np.ndarray, placed: list[anatomy.Structure], res: Resolution
) -> FEModel:
    """The mesh with its tissue labels: the mesher's ``regions`` (M,), the labels-only
    tissues (the mediastinum) labelled by centroid, the soft tissue split by depth."""
    names = {v: k for k, v in label_ids().items()}
    labels = anatomy.label_regions(
        regions,
        nodes[tets].mean(axis=1),
        placed,
        SOFT_LABEL,
        also=res.labels_only,
        min_radius_mm=res.region_min_radius_mm,
    )
    model = FEModel.from_arrays(nodes, tets, labels, label_names=names, title=f"iavca standard anatomy ({res.name})")
    return model.with_labels(split_soft_tissue(model, float(tissue_table()["fat_depth_mm"])), names)


def build(
    res: Resolution, body: StandardBody | None = None, assets: MakeHumanAssets | None = None
) -> tuple[FEModel, np.ndarray, np.ndarray]:
    """The standard anatomy at ``res``: (model, skin triangle (S,), barycentric (S, 3)) where
    the last two embed each boundary node of the model (``model.boundary_nodes`` order) in
    the MakeHuman skin."""
    assets = assets or MakeHumanAssets()
    body = body or standard_body(assets)
    skin_v, skin_f = body.surface.vertices_mm, body.surface.triangles
    if res.skin_vertices:
        remesh = coarse_skin if res.skin_vertices < len(skin_v) else even_skin
        skin_v, skin_f = remesh(skin_v, skin_f, res.skin_vertices)
    placed = anatomy.place(
        body.joints_mm,
        body.heads_mm,
        body.surface.vertices_mm,
        body.surface.triangles,
        min_layer_mm=res.min_layer_mm,
        min_knee_space_mm=res.min_knee_space_mm,
    )
    labels_only = labels_only_tissues(res.labels_only)
    fitted = anatomy.fit(
        [s for s in placed if s.name not in labels_only],
        skin_v,
        skin_f,
        edge_mm=res.edge_mm,
        min_edge_mm=res.min_edge_mm,
        clearance_mm=res.clearance_mm,
    )
    inserted = _joints_inside(body.joints_mm, skin_v, skin_f)
    nodes, tets, labels = tetrahedralize(skin_v, skin_f, fitted, inserted, res)
    keep = drop_caps(nodes, tets)  # flat tets on the skin: no node move can mend them
    tets, regions = tets[keep], labels[keep]
    n_skin = len(skin_v)
    joint_index = np.arange(n_skin, n_skin + len(inserted))
    fixed = np.zeros(len(nodes), bool)
    fixed[joint_index] = True  # the joint centres
    pinned = fixed.copy()  # for the node moves: the skin too, unless clustered (its vertices are embedded after)
    pinned[:n_skin] = res.skin_vertices == 0
    before = assess(_labelled(nodes, tets, regions, placed, res))
    for _ in range(res.improve_rounds):
        if res.swap_iterations:
            nodes, tets, regions = swap_improve(nodes, tets, regions, fixed, iterations=res.swap_iterations)
        model = _labelled(nodes, tets, regions, placed, res)
        nodes = improve_quality(
            model, pinned, sweeps=res.smoothing_sweeps, normals=interface_normals(model, materials=regions)
        ).nodes_mm
    if res.needle_altitude_mm > 0:  # what node moves cannot mend: a short edge collapsed
        on_boundary = np.zeros(len(nodes), bool)
        on_boundary[outer_faces(tets, len(nodes)).ravel()] = True
        collapsed = collapse_needles(
            nodes,
            tets,
            regions,
            fixed,
            on_boundary,
            min_altitude_mm=res.needle_altitude_mm,
            min_dihedral_deg=res.needle_dihedral_deg,
        )
        nodes, tets, regions = collapsed.nodes_mm, collapsed.tets, collapsed.labels
        joint_index = collapsed.new_of_old[joint_index]
    model = _labelled(nodes, tets, regions, placed, res)
    after = assess(model)
    log.info(
        "standard %s: scaled Jacobian < 0.2 %.2f%% -> %.2f%%, inverted %d -> %d",
        res.name,
        100 * before.share_sj_below_threshold,
        100 * after.share_sj_below_threshold,
        before.n_inverted,
        after.n_inverted,
    )
    node_of = dict(zip(inserted, joint_index.tolist()))
    tree = cKDTree(nodes)
    joint_nodes = np.array(
        [node_of[name] if name in node_of else int(tree.query(xyz)[1]) for name, xyz in body.joints_mm.items()]
    )
    sets = joint_node_sets(body.joints_mm, joint_nodes)
    model = FEModel.from_arrays(
        model.nodes_mm, model.tets, model.labels, label_names=model.label_names, node_sets=sets, title=model.title
    )
    boundary = model.boundary_nodes
    tri, bary = _skin_embedding(model.nodes_mm[boundary], body.surface.vertices_mm, body.surface.triangles)
    return model, tri, bary


def build_and_save(name: str, path=None, *, overwrite: bool = False):
    """Build the standard anatomy at resolution ``name`` and write it as package data (or to
    ``path``); returns the path."""
    import datetime
    import importlib.metadata

    res = resolution(name)
    start = time.perf_counter()
    assets = MakeHumanAssets()
    body = standard_body(assets)
    model, tri, bary = build(res, body, assets)
    q = assess(model)
    meta = {
        "resolution": dataclasses.asdict(res),
        "built": datetime.date.today().isoformat(),
        "iavca": importlib.metadata.version("iavca"),
        "tetgen": importlib.metadata.version("tetgen"),
        **({"gmsh": importlib.metadata.version("gmsh")} if res.swap_iterations else {}),
        "seconds": round(time.perf_counter() - start, 1),
        "quality": {
            "inverted": q.n_inverted,
            "share_below_0_2": q.share_sj_below_threshold,
            "min_dihedral_deg": q.min_dihedral_deg,
        },
        "rebuild": f"iavca avatar build-standard --resolution {name}",
    }
    return save(
        path or data_path(name), model, tri, bary, body.joints_mm, body.surface.vertices_mm, meta, overwrite=overwrite
    )
