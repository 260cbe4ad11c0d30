"""The gate's element-level solvers: the repair cascade, the optimization step and the
smoothing pass, each a function of a posed model and bounds in mean edge lengths.

:func:`repair_frame` untangles a deformed frame: first the soft-tissue nodes around the
inverted elements move with bone and skin nodes fixed; where elements stay inverted (most then
have three or four nodes on the skin: thin elements at a skin fold), their skin nodes are freed
as well, in passes over wider regions (:attr:`GateSettings.skin_passes`, then
:attr:`GateSettings.wider_passes`). Bone nodes never move.
"""

from __future__ import annotations

import logging

import numpy as np

from ..anatomy.parts import Parts
from ..mesh.cascade import Positions, Stage, run_cascade
from ..mesh.contact import Obstacles, Planes
from ..mesh.model import FEModel
from ..mesh.quality import scaled_jacobians
from ..mesh.smoothing import improve_quality, interface_normals
from ..mesh.untangling import untangle_region
from .settings import GateSettings

log = logging.getLogger(__name__)

DEFAULT_SETTINGS = GateSettings()


def repair_thresholds(rest_sj: np.ndarray, settings: GateSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """(M,) the scaled Jacobian each element of a repaired frame must reach:
    ``untangled_sj``, or ``rest_sj_share`` of its rest scaled Jacobian ``rest_sj`` (M,) if that
    is lower (always above 0: an inverted element is always repaired)."""
    return np.minimum(settings.untangled_sj, settings.rest_sj_share * np.asarray(rest_sj, dtype=float))


def repair_frame(
    posed: FEModel,
    parts: Parts,
    rest_mm: np.ndarray,
    edges_mm: np.ndarray,
    *,
    sj: np.ndarray | None = None,
    start_mm: np.ndarray | None = None,
    below: np.ndarray | float | None = None,
    obstacles: Obstacles | None = None,
    settings: GateSettings = DEFAULT_SETTINGS,
) -> tuple[np.ndarray, np.ndarray]:
    """((N, 3) positions, (M,) their scaled Jacobians) of a deformed frame untangled
    (:func:`iavca.mesh.untangling.untangle_region`, the rest shapes ``rest_mm`` (N, 3) as
    targets), as the module docstring says. No node ends farther from its deformed position
    than ``max_repair_move_edges`` of its mean edge length (``edges_mm`` (N,), at rest) in the
    first pass, and than the bounds of the skin and wider passes in the later ones (the last:
    interior nodes five, skin nodes six).

    :param sj: (M,) the scaled Jacobians of the positions the repair starts from, if known.
    :param start_mm: (N, 3) where the repair starts (e.g. the previous frame's repair offsets
        added; within the bounds of ``posed``), else at ``posed``'s nodes.
    :param below: the scaled Jacobian each element must reach, for all or (M,) per element
        (:func:`repair_thresholds`; default ``untangled_sj``): a pass follows while one is below
        it. The regions grow around every element below ``untangled_sj``.
    :param obstacles: the posed bones, to keep the moved nodes out of them (:mod:`iavca.mesh.contact`).
    """
    s = settings
    below = s.untangled_sj if below is None else below
    bone = parts.segmentation.node_is_bone
    skin = posed.on_boundary
    fixed = [bone | skin]  # the nodes held still, one fewer skin patch after each pass
    common = dict(
        rest_mm=rest_mm,
        threshold=s.untangled_sj,
        target=below,
        origin_mm=posed.nodes_mm,
        obstacles=obstacles,
        edges_mm=edges_mm,
    )

    def first(p: Positions) -> Positions:
        start = posed if start_mm is None else posed.with_nodes(start_mm)
        r = untangle_region(
            start,
            fixed=fixed[0],
            max_move_mm=s.max_repair_move_edges * edges_mm,
            rings=s.repair_rings,
            sj=sj,
            **common,
            **s.first_pass,
        )
        return Positions(r.nodes_mm, r.scaled_jacobians)

    def skin_pass(rings: int, interior_edges: float, skin_rings: int, skin_edges: float) -> Stage:
        def run(p: Positions) -> Positions:
            left = np.flatnonzero(p.scaled_jacobians < below)
            around = posed.nodes_within(posed.tets[left], skin_rings)
            freed = around[skin[around] & ~bone[around] & fixed[0][around]]  # bone nodes never move
            fixed[0] = fixed[0].copy()
            fixed[0][freed] = False
            log.info(
                "repair: %d elements still inverted; freeing %d more skin nodes around them", left.size, freed.size
            )
            limit = np.where(skin, skin_edges, interior_edges) * edges_mm
            r = untangle_region(
                posed.with_nodes(p.nodes_mm),
                fixed=fixed[0],
                max_move_mm=limit,
                rings=rings,
                sj=p.scaled_jacobians,
                **common,
            )
            return Positions(r.nodes_mm, r.scaled_jacobians)

        return Stage(
            f"skin freed {skin_rings} rings around, {rings} rings",
            run,
            needed=lambda p: bool(np.any(p.scaled_jacobians < below)),
        )

    stages = [
        Stage("soft tissue, skin fixed", first),
        *(skin_pass(*bounds) for bounds in (*s.skin_passes, *s.wider_passes)),
    ]
    done = run_cascade(Positions(posed.nodes_mm, sj), stages).positions
    return done.nodes_mm, done.scaled_jacobians


def optimize_frame(
    posed: FEModel,
    rest_mm: np.ndarray,
    edges_mm: np.ndarray,
    fixed: np.ndarray,
    target: np.ndarray,
    *,
    sj: np.ndarray | None = None,
    obstacles: Obstacles | None = None,
    hold: np.ndarray | None = None,
    settings: GateSettings = DEFAULT_SETTINGS,
    planes: Planes | None = None,
) -> np.ndarray:
    """(N, 3) positions of a frame after the optimization step: the simultaneous untangling and
    smoothing solver (:func:`iavca.mesh.untangling.untangle_region`, the rest shapes ``rest_mm``
    (N, 3) as targets) over the elements below their ``target`` (M,) and ``optimize_rings``
    rings, the nodes not ``fixed`` (N,) bool nor in ``hold`` (K,) moving within
    ``optimize_edges`` of their mean edge length ``edges_mm`` (N,), kept out of the
    ``obstacles`` if given and on the outer side of ``planes`` if given; ``optimize_iterations``
    iterations keeping ``optimize_memory``
    corrections, delta ``optimize_delta``. ``sj``
    (M,): the frame's scaled Jacobians, if known. Positions that invert an element are left out
    (:func:`without_new_inversions`)."""
    s = settings
    fixed = np.array(fixed, bool)
    if hold is not None:
        fixed[hold] = True
    sj = scaled_jacobians(posed.nodes_mm, posed.tets) if sj is None else sj
    result = untangle_region(
        posed,
        rest_mm,
        fixed,
        s.optimize_edges * edges_mm,
        rings=s.optimize_rings,
        threshold=target,
        target=target,
        sj=sj,
        stages=1,
        iterations=s.optimize_iterations,
        obstacles=obstacles,
        edges_mm=edges_mm,
        delta=s.optimize_delta,
        memory=s.optimize_memory,
        planes=planes,
    )
    log.info(
        "optimization pass: %d free nodes; elements below their aim %d -> %d",
        result.n_free,
        result.inverted_before,
        result.inverted_after,
    )
    return without_new_inversions(posed, result.nodes_mm, result.scaled_jacobians, sj)


def without_new_inversions(
    posed: FEModel, nodes_mm: np.ndarray, sj_after: np.ndarray, sj_before: np.ndarray
) -> np.ndarray:
    """``nodes_mm`` (N, 3), or ``posed``'s positions if they invert an element (``sj_after`` <= 0
    where ``sj_before`` > 0, both (M,)): the optimization step never inverts what it was given
    (its solver's barrier makes that rare; putting back only the nodes around the inverted
    element inverted its neighbours)."""
    inverted = np.flatnonzero((sj_after <= 0.0) & (sj_before > 0.0))
    if not inverted.size:
        return nodes_mm
    log.warning("optimization pass: it inverted %d elements, left out", inverted.size)
    return posed.nodes_mm.copy()


def improve_frame(
    posed: FEModel,
    parts: Parts,
    edges_mm: np.ndarray,
    interfaces: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    hold: np.ndarray | None = None,
    settings: GateSettings = DEFAULT_SETTINGS,
) -> np.ndarray:
    """(N, 3) positions of a repaired frame after the smoothing pass: the free nodes of its
    elements below scaled Jacobian 0.2 moved where that raises them, bone nodes fixed,
    interface and skin nodes sliding along their surface, within ``improve_skin_edges`` (skin)
    or ``improve_edges`` of their mean edge length ``edges_mm`` (N,), ``improve_sweeps``
    sweeps. A node moves only where the worst element around it gets better. ``interfaces``:
    the mesh's :func:`smoothing_interfaces`, if known; ``hold`` (K,) more nodes kept fixed."""
    s = settings
    if interfaces is None:
        interfaces = smoothing_interfaces(posed)
    skin = posed.on_boundary
    normals = interface_normals(posed, faces=interfaces)
    limit = edges_mm * np.where(skin, s.improve_skin_edges, s.improve_edges)
    fixed = parts.segmentation.node_is_bone.copy()
    if hold is not None:
        fixed[hold] = True
    return improve_quality(
        posed, fixed, sweeps=s.improve_sweeps, normals=normals, n_random=8, max_move_mm=limit
    ).nodes_mm


def smoothing_interfaces(model: FEModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`iavca.mesh.smoothing.interface_faces` of ``model``'s smoothing materials
    (:func:`iavca.avatars.store.smoothing_materials`): the surfaces the smoothing pass's nodes
    slide along. They depend on the topology only."""
    from ..avatars.store import smoothing_materials
    from ..mesh.smoothing import interface_faces

    return interface_faces(model.tets, smoothing_materials(model), model.n_nodes)
