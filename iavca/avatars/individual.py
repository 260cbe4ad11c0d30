"""Individualization: the standard anatomy deformed into one individual's body.

Every avatar keeps the standard anatomy's node and element order (node-to-node and
element-to-element correspondence, as the report's IAVCAs). For a target skin (a MakeHuman
body with the base mesh's vertex order) and its joint centres:

1. skin nodes move exactly as the target skin does at their barycentric embedding in the
   MakeHuman skin triangles (``StandardAnatomy.skin_triangle`` / ``skin_bary``): a node on
   the standard skin lands on the target skin;
2. a thin-plate spline (:class:`iavca.mesh.rbf.ThinPlateSpline`) of the displacements of
   ``n_controls`` skin nodes (farthest-point subset) and of the joint centres places every
   node provisionally;
3. each bone label is set to the affine map that best fits those positions on its nodes,
   passing through its joint-centre nodes (bones are scaled and sheared per segment, never
   bent), and the joint-centre nodes go exactly onto the target joint centres;
4. the soft tissue and organs follow a second spline from the skin, the bone surfaces and
   the joint nodes (the report's hybrid: soft tissue morphed from skin and bone nodes);
5. a quality repair (:func:`iavca.mesh.smoothing.improve_quality`, joint nodes fixed): first
   inverted elements are untangled (skin and bone-surface nodes may slide along their
   surfaces there; what stays inverted goes to :func:`iavca.mesh.untangling.untangle_region`, the
   standard anatomy's element shapes as targets), then poor elements improved with the
   bones' inner nodes fixed, skin nodes sliding along the skin by at most
   ``SKIN_SLIDE_EDGES`` and bone-surface nodes along the bone surface by at most
   ``BONE_SLIDE_EDGES`` (a bone keeps its surface; where that surface creases its nodes stay;
   the pieces that follow the spline move freely within that bound).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..mesh.cascade import Positions, Stage, run_cascade
from ..mesh.metrics import needle_elements
from ..mesh.model import FEModel, connected_pieces
from ..mesh.quality import assess, scaled_jacobians
from ..mesh.rbf import ThinPlateSpline
from ..mesh.relocate import relocate_needles
from ..mesh.selfcontact import uncross_skin
from ..mesh.smoothing import improve_quality, interface_normals, mean_edge_lengths, untangle_patches_nodewise
from ..mesh.untangling import untangle_region
from .store import StandardAnatomy
from .tissues import mesher_regions

log = logging.getLogger(__name__)

#: An element is untangled once its scaled Jacobian reaches this (the repair's aim).
UNTANGLED_SJ = 1e-3
#: The last untangling stage (:func:`iavca.mesh.untangling.untangle_region`): element rings freed
#: around what is still inverted, and how far a node may move, in mean edge lengths.
UNTANGLE_RINGS = 3
UNTANGLE_BOUND_EDGES = 2.0

#: The needle elements an explicit solver's time step suffers from (below either bound, as the
#: standard anatomy's build removes them: ``resolutions.toml``), lifted after the repair towards
#: scaled Jacobian NEEDLE_TARGET_SJ; bone-surface and skin nodes move at most this far for it
#: (a bone keeps its shape and the skin its place to within a millimetre).
NEEDLE_ALTITUDE_MM = 0.5
NEEDLE_DIHEDRAL_DEG = 5.0
NEEDLE_TARGET_SJ = 0.3
NEEDLE_BONE_MOVE_MM = 2.0
NEEDLE_SKIN_MOVE_MM = 1.0
#: rounds of the lift, each seeded by what the last one left
NEEDLE_ROUNDS = 3
#: ... and what they leave is relocated, each node moving at most this far from where the lift
#: left it (twice the altitude bound: a needle needs about that much, the skin and bones keep
#: their shape to within it)
NEEDLE_RELOCATE_MM = 1.0

#: A joint centre this close to a bone's nodes pins the bone's affine map (the knee centre
#: pins femur and tibia, the hip centre the femur).
JOINT_REACH_MM = 30.0
#: A bone piece thinner than this (RMS spread of its nodes along its thinnest direction, mm)
#: gets a similarity map, not an affine one.
MIN_AFFINE_SPREAD_MM = 6.0
#: Bone pieces with fewer nodes (the small resolution's cervical vertebrae and discs) follow
#: the first spline instead of a map of their own, so the thin gaps between them stay valid.
MIN_MAPPED_NODES = 130
#: Depth over which the skin's own movement (beyond the spline's) fades out, mm.
SKIN_LAYER_MM = 30.0
#: In the last quality stage skin nodes slide in the skin's tangent plane by at most this many
#: mean edge lengths (a quarter edge, ~2 mm at standard: off the target skin by under 0.1 mm
#: where its radius of curvature is 20 mm or more; at sharper creases they stay fixed).
SKIN_SLIDE_EDGES = 0.25
#: ... and bone-surface nodes slide along the bone surface by at most this many, while the
#: nodes of the splined bone pieces (vertebrae, discs, clavicles, patellae, hand bones) move
#: freely within the same bound: thin soft layers on bone are the small mesh's poor elements.
BONE_SLIDE_EDGES = 0.5


def _untangling_stages(
    model: FEModel, src: np.ndarray, fixed: np.ndarray, normals: np.ndarray, sweeps: int
) -> list[Stage]:
    """The individualization's repair cascade (:func:`iavca.mesh.cascade.run_cascade`) of the
    mapped ``model``, joint nodes ``fixed``: smoothing that untangles (skin and bone-surface
    nodes sliding along ``normals``), then where surfaces crease every free node moving, then the
    simultaneous untangler with the standard shapes ``src`` (N, 3) as targets."""
    tets = model.tets

    def below(p: Positions) -> bool:
        return bool(np.any(p.scaled_jacobians < UNTANGLED_SJ))

    def smoothing(p: Positions) -> Positions:
        done = improve_quality(
            model.with_nodes(p.nodes_mm), fixed, threshold=UNTANGLED_SJ, sweeps=sweeps, normals=normals, n_random=8
        )
        return Positions(done.nodes_mm, scaled_jacobians(done.nodes_mm, tets))

    def patches(p: Positions) -> Positions:
        nodes = untangle_patches_nodewise(model.with_nodes(p.nodes_mm), fixed)
        return Positions(nodes, scaled_jacobians(nodes, tets))

    def solver(p: Positions) -> Positions:
        at = model.with_nodes(p.nodes_mm)
        bound = UNTANGLE_BOUND_EDGES * mean_edge_lengths(at)
        done = untangle_region(at, src, fixed, bound, rings=UNTANGLE_RINGS, sj=p.scaled_jacobians)
        return Positions(done.nodes_mm, done.scaled_jacobians)

    return [
        Stage("smoothing", smoothing),
        Stage("patches reset", patches, below),
        Stage("simultaneous untangler", solver, below),
    ]


def _lift_needles(
    model: FEModel, std: StandardAnatomy, bone_node: np.ndarray, on_bone_surface: np.ndarray
) -> np.ndarray:
    """(N, 3) ``model``'s nodes with its needle elements (below ``NEEDLE_ALTITUDE_MM`` or
    ``NEEDLE_DIHEDRAL_DEG``: where two bones mapped apart squeeze the tissue between them, or
    the repair left an element just past flat) lifted by the simultaneous untangler towards the
    standard shapes (which have none), seeded by them and solved to scaled Jacobian
    ``NEEDLE_TARGET_SJ``: their free nodes within two element rings move, bone-surface nodes
    (``on_bone_surface`` (N,) bool; ``bone_node`` (N,) bool: every bone node) by at most
    ``NEEDLE_BONE_MOVE_MM``, skin nodes by at most ``NEEDLE_SKIN_MOVE_MM`` (off the
    target skin by that much at most), inner bone and joint nodes never; up to
    ``NEEDLE_ROUNDS`` rounds, each kept only when it leaves fewer needles and nothing inverted;
    what they leave is relocated one node at a time, each within ``NEEDLE_RELOCATE_MM`` of
    where the lift left it, inner bone nodes too (a bone's inside, e.g. the mandible's, has its
    own needles; its surface nodes stay within the bound), joint nodes never
    (:func:`iavca.mesh.relocate.relocate_needles`)."""
    bound_rad = np.radians(NEEDLE_DIHEDRAL_DEG)
    needles = needle_elements(model.nodes_mm, model.tets, NEEDLE_ALTITUDE_MM, bound_rad)
    if not needles.size:
        return model.nodes_mm
    fixed = bone_node & ~on_bone_surface  # inner bone
    fixed[std.joint_nodes] = True
    bound = mean_edge_lengths(model)
    bound[on_bone_surface] = NEEDLE_BONE_MOVE_MM
    bound[model.on_boundary] = np.minimum(bound[model.on_boundary], NEEDLE_SKIN_MOVE_MM)
    nodes, left = model.nodes_mm, needles
    for _ in range(NEEDLE_ROUNDS):  # each round seeded afresh, every bound from where the first started
        seed = np.zeros(model.n_elements, bool)
        seed[left] = True
        done = untangle_region(
            model.with_nodes(nodes),
            np.asarray(std.nodes_mm),
            fixed,
            bound,
            rings=2,
            threshold=np.where(seed, 1.0, UNTANGLED_SJ),
            target=np.where(seed, NEEDLE_TARGET_SJ, UNTANGLED_SJ),
            origin_mm=model.nodes_mm,
        )
        after = needle_elements(done.nodes_mm, model.tets, NEEDLE_ALTITUDE_MM, bound_rad)
        if after.size >= left.size or np.any(scaled_jacobians(done.nodes_mm, model.tets) <= 0.0):
            break
        nodes, left = done.nodes_mm, after
        if not left.size:
            break
    remaining = left.size
    if remaining:  # what the untangler leaves, each free node moved to lift its star's worst
        still = np.zeros(model.n_nodes, bool)
        still[std.joint_nodes] = True  # inner bone nodes may move here: the bone's surface keeps its place
        relocated = relocate_needles(
            nodes,
            model.tets,
            model.node_elements,
            ~still,
            np.minimum(bound, NEEDLE_RELOCATE_MM),
            min_altitude_mm=NEEDLE_ALTITUDE_MM,
            min_dihedral_deg=NEEDLE_DIHEDRAL_DEG,
        )
        nodes, remaining = relocated.nodes_mm, relocated.needles_after
    log.info("needle elements (altitude, dihedral): %d -> %d", needles.size, remaining)
    return nodes


def _uncross_skin(model: FEModel, std: StandardAnatomy, bone_node: np.ndarray) -> np.ndarray:
    """(N, 3) ``model``'s nodes with no skin triangles crossing each other: where two parts of
    the target surface touch (at small resolution the hands on the thighs and the toes: 10-18
    crossing pairs, 1-3 skin nodes inside the body), the corners of the crossing triangles are
    moved one at a time (:func:`iavca.mesh.selfcontact.uncross_skin`), each at most its mean
    edge length, keeping the needle bounds; bone and joint nodes stay."""
    movable = ~bone_node
    movable[std.joint_nodes] = False
    done = uncross_skin(
        model.nodes_mm,
        model.boundary_faces,
        model.tets,
        model.node_elements,
        movable,
        mean_edge_lengths(model),
        min_altitude_mm=NEEDLE_ALTITUDE_MM,
        min_dihedral_deg=NEEDLE_DIHEDRAL_DEG,
    )
    return done.nodes_mm


@dataclass(frozen=True)
class IndividualReport:
    """What individualization did: controls, inverted elements before and after the repair,
    the share below scaled Jacobian 0.2, the smallest dihedral angle, and the time."""

    n_controls: int
    inverted_before_repair: int
    inverted: int
    share_below_0_2: float
    min_dihedral_deg: float
    seconds: float


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points spread over ``points`` (N, 3) by farthest-point sampling (seeded
    at the first point: deterministic)."""
    k = min(k, len(points))
    chosen = np.empty(k, np.int64)
    chosen[0] = 0
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def _similarity_fit(source: np.ndarray, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(4, 3) map ``[x 1] @ A`` of a rotation, a uniform scale and a translation fitting source
    to target in weighted least squares (Umeyama 1991)."""
    w = weight / weight.sum()
    mu_s, mu_t = w @ source, w @ target
    s, t = source - mu_s, target - mu_t
    u, sigma, vt = np.linalg.svd((t * w[:, None]).T @ s)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    scale = float(np.trace(np.diag(sigma) @ d) / (w @ np.einsum("ij,ij->i", s, s)))
    linear = (scale * rotation).T
    return np.vstack([linear, mu_t - mu_s @ linear])


def _affine_fit(source: np.ndarray, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(4, 3) affine map ``[x 1] @ A`` minimizing the weighted squared error source -> target;
    the similarity fit instead where an affine map is ill-posed or would flip the piece (flat
    or small pieces such as discs: their thin direction is barely sampled)."""
    x = np.column_stack([source, np.ones(len(source))]) * weight[:, None]
    fit = np.linalg.lstsq(x, target * weight[:, None], rcond=None)[0]
    spread = np.linalg.svd(source - source.mean(axis=0), compute_uv=False) / np.sqrt(len(source))
    stretch = np.linalg.svd(fit[:3], compute_uv=False)
    if spread.min() < MIN_AFFINE_SPREAD_MM or np.linalg.det(fit[:3]) <= 0 or stretch.max() > 2.0 * stretch.min():
        return _similarity_fit(source, target, weight)
    return fit


def _bone_pieces(tets: np.ndarray, labels: np.ndarray, bone_labels, n_nodes: int) -> list[np.ndarray]:
    """Node indices of each connected piece of each bone label (each vertebra and disc is its
    own piece: the column bends between them)."""
    return [
        piece for label in bone_labels for piece in connected_pieces(tets[labels == label], n_nodes) if piece.size >= 4
    ]


def _fade_in(at: np.ndarray, residual: np.ndarray, points: np.ndarray, k: int = 8) -> np.ndarray:
    """``residual`` (S, 3) known at ``at`` (S, 3), carried to ``points`` (K, 3): inverse-distance
    mean of the ``k`` nearest, times ``(1 - d / SKIN_LAYER_MM)^2`` of the nearest distance d."""
    d, idx = cKDTree(at).query(points, k=k, distance_upper_bound=SKIN_LAYER_MM)
    ok = np.isfinite(d)
    w = np.where(ok, 1.0 / np.maximum(d, 1e-6), 0.0)
    total = w.sum(axis=1)
    near = total > 0
    out = np.zeros_like(points)
    safe_idx = np.where(ok, idx, 0)
    out[near] = np.einsum("pk,pkd->pd", w[near], residual[safe_idx[near]]) / total[near, None]
    fade = np.clip(1.0 - d[:, 0] / SKIN_LAYER_MM, 0.0, 1.0) ** 2
    return out * fade[:, None]


def _spline_moves(centres: np.ndarray, moves: np.ndarray, points: np.ndarray, chunk: int) -> np.ndarray:
    """The thin-plate spline of ``moves`` (n, 3) at ``centres`` (n, 3), at ``points`` (K, 3)."""
    spline = ThinPlateSpline(centres)
    coeffs = spline.coefficients(moves)
    return (
        np.vstack([spline.kernel_block(points[a : a + chunk]) @ coeffs for a in range(0, len(points), chunk)])
        if len(points)
        else np.zeros((0, 3))
    )


def individualize(
    std: StandardAnatomy,
    skin_mm: np.ndarray,
    skin_triangles: np.ndarray,
    joints_mm: dict[str, np.ndarray],
    *,
    n_controls: int = 1500,
    title: str = "",
    repair_sweeps: int = 40,
    quality_sweeps: int = 30,
    chunk: int = 20000,
) -> tuple[FEModel, IndividualReport]:
    """The standard anatomy deformed into the body with MakeHuman skin ``skin_mm`` (13,380, 3)
    (self-intersection free; triangles ``skin_triangles`` (T, 3)) and joint centres
    ``joints_mm`` (mm, avatar frame).

    :returns: the individual's model (standard topology, label table, joint-centre node sets)
        and an :class:`IndividualReport`.
    """
    start = time.perf_counter()
    src = np.asarray(std.nodes_mm)
    corners = np.asarray(skin_triangles)[std.skin_triangle]  # (S, 3) MakeHuman vertices around each skin node
    skin_move = np.einsum("sk,skd->sd", std.skin_bary, skin_mm[corners] - std.makehuman_skin_mm[corners])
    skin_target = src[std.skin_nodes] + skin_move
    skin_nodes = np.asarray(std.skin_nodes)
    joint_nodes = np.asarray(std.joint_nodes)
    joint_src = np.array([std.joints_mm[k] for k in range(len(std.joint_names))])
    joint_dst = np.array([joints_mm[name] for name in std.joint_names])

    # pass 1: a spline from the skin and the joint centres places the bones provisionally
    picked = skin_nodes[farthest_points(src[skin_nodes], n_controls)]
    final = np.full(src.shape, np.nan)
    final[skin_nodes] = skin_target
    final[joint_nodes] = joint_dst
    labels = np.asarray(std.labels)
    tets = np.asarray(std.tets)
    pieces = _bone_pieces(tets, labels, std.bone_labels, len(src))
    in_bone = np.unique(np.concatenate(pieces)) if pieces else np.zeros(0, np.int64)
    provisional = np.full(src.shape, np.nan)
    centres = np.vstack([src[picked], joint_src])
    provisional[in_bone] = src[in_bone] + _spline_moves(
        centres, np.vstack([final[picked] - src[picked], joint_dst - joint_src]), src[in_bone], chunk
    )

    # bones: the affine map that best fits the provisional positions, through their joint nodes
    bone_node = np.zeros(len(src), bool)
    weight = np.ones(len(src))
    weight[joint_nodes] = 1e3
    joint_tree = cKDTree(joint_src)
    splined = np.zeros(len(src), bool)
    for nodes in pieces:
        bone_node[nodes] = True
        if nodes.size < MIN_MAPPED_NODES:  # too few nodes to carry a map of their own
            final[nodes] = provisional[nodes]
            splined[nodes] = True
            continue
        # the joint centres at the bone's ends (within JOINT_REACH_MM) pin its map as well
        near = np.unique(np.concatenate(joint_tree.query_ball_point(src[nodes], JOINT_REACH_MM))).astype(np.int64)
        fit = _affine_fit(
            np.vstack([src[nodes], joint_src[near]]),
            np.vstack([provisional[nodes], joint_dst[near]]),
            np.concatenate([weight[nodes], np.full(near.size, 1e3)]),
        )
        final[nodes] = np.column_stack([src[nodes], np.ones(nodes.size)]) @ fit
    final[skin_nodes] = skin_target  # a bone touching the skin does not move it
    final[joint_nodes] = joint_dst

    # pass 2: the soft tissue follows a spline from the skin, the bone surfaces and the joints
    # (the report's hybrid: soft tissue morphed from skin and bone nodes)
    soft_node = np.zeros(len(src), bool)
    soft_node[tets[~np.isin(labels, std.bone_labels)].ravel()] = True
    on_bone_surface = bone_node & soft_node  # (N,) bone nodes shared with soft tissue
    bone_surface = np.flatnonzero(on_bone_surface)
    controls = np.unique(
        np.concatenate(
            [
                picked,
                bone_surface[farthest_points(src[bone_surface], n_controls // 2)] if bone_surface.size else [],
                joint_nodes,
            ]
        )
    ).astype(np.int64)
    free = np.flatnonzero(np.isnan(final[:, 0]))
    at = np.concatenate([free, skin_nodes])
    moved = src[at] + _spline_moves(src[controls], final[controls] - src[controls], src[at], chunk)
    final[free] = moved[: free.size]
    # the spline matches the skin only at its controls: carry what it misses at every skin node
    # (toes, lips, folds) into the layer below the skin, fading out over SKIN_LAYER_MM
    final[free] += _fade_in(src[skin_nodes], skin_target - moved[free.size :], src[free])
    out = final
    n_centres = len(controls)

    model = std.model(out, title=title)
    inverted_before = int(np.sum(scaled_jacobians(out, model.tets) <= 0.0))
    # repair, in two stages: untangle inverted elements, letting skin and bone-surface nodes
    # slide along their surfaces where they must (toes that crowd on the target skin, a foot
    # bone close to the sole), then improve poor elements with skin and bone-surface nodes
    # sliding a little along their surfaces and inner bone nodes fixed. Joint nodes never move.
    fixed = np.zeros(len(src), bool)
    fixed[joint_nodes] = True
    normals = interface_normals(model, materials=mesher_regions(model.labels, std.labels_only))
    normals[fixed] = 0.0
    if inverted_before:
        repaired = run_cascade(Positions(out, None), _untangling_stages(model, src, fixed, normals, repair_sweeps))
        model = model.with_nodes(repaired.positions.nodes_mm)
    sliding_bone = bone_node & np.any(normals != 0.0, axis=1)  # a creased bone surface gives no normal: fixed
    fixed |= bone_node & ~sliding_bone & ~splined
    normals[fixed | splined] = 0.0  # a splined piece's nodes move freely, a little
    edges = mean_edge_lengths(model)
    slide = np.full(len(src), np.inf)  # skin and bone-surface nodes slide along their surfaces, a little
    moving_bone = sliding_bone | splined
    slide[moving_bone] = BONE_SLIDE_EDGES * edges[moving_bone]
    slide[skin_nodes] = np.minimum(slide[skin_nodes], SKIN_SLIDE_EDGES * edges[skin_nodes])
    repaired = improve_quality(model, fixed, sweeps=quality_sweeps, normals=normals, n_random=8, max_move_mm=slide)
    model = model.with_nodes(_lift_needles(model.with_nodes(repaired.nodes_mm), std, bone_node, on_bone_surface))
    model = model.with_nodes(_uncross_skin(model, std, bone_node))
    q = assess(model)
    report = IndividualReport(
        n_centres,
        inverted_before,
        q.n_inverted,
        q.share_sj_below_threshold,
        q.min_dihedral_deg,
        time.perf_counter() - start,
    )
    log.info(
        "individualized %s: %d controls, inverted %d -> %d, %.2f%% below SJ 0.2, %.1f s",
        title or "body",
        report.n_controls,
        inverted_before,
        q.n_inverted,
        100 * q.share_sj_below_threshold,
        report.seconds,
    )
    return model, report
