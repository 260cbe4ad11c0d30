"""The avatar's own bones as the scaled skeleton's geometry, for the OpenSim GUI.

Each skeleton body gets the outer surface of the avatar's bone elements that follow it
(``Geometry/<body>.stl``, in the body's frame, metres) attached as a ``Mesh``, so that the
``skeleton.osim`` iavca writes, opened in OpenSim with the applied ``.mot``, shows the avatar's
skeleton moving. OpenSim finds the files in the ``Geometry`` folder beside the model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_outputs
from ..mesh.model import outer_faces
from .bindings import opensim as osim
from .model import BodyPoses

log = logging.getLogger(__name__)

GEOMETRY_FOLDER = "Geometry"


@dataclass(frozen=True)
class BoneGeometry:
    """What :func:`attach_bone_geometry` wrote: body name -> its ``.stl`` file."""

    osim_path: Path
    files: dict[str, Path]


def bone_surfaces(
    nodes_mm: np.ndarray, tets: np.ndarray, node_segment: np.ndarray, node_is_bone: np.ndarray, segments
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Segment name -> (node indices (K,), triangles (T, 3) into them): the outer surface of the
    bone elements (all four nodes bone) of each segment, by their first node's segment."""
    tets = np.asarray(tets)
    bone = np.all(node_is_bone[tets], axis=1)
    owner = node_segment[tets[:, 0]]
    out = {}
    for k, name in enumerate(segments):
        mine = tets[bone & (owner == k)]
        if not len(mine):
            continue
        faces = outer_faces(mine, len(nodes_mm))
        used, triangles = np.unique(faces, return_inverse=True)
        out[name] = (used, triangles.reshape(-1, 3))
    return out


def attach_bone_geometry(
    osim_path: str | Path,
    nodes_mm: np.ndarray,
    tets: np.ndarray,
    node_segment: np.ndarray,
    node_is_bone: np.ndarray,
    segments,
    rest: BodyPoses,
    avatar_from_opensim,
) -> BoneGeometry:
    """Write each segment's bone surface (:func:`bone_surfaces`) at rest into
    ``Geometry/<body>.stl`` beside ``osim_path``, in the body's frame at the ``rest`` pose
    (metres; ``avatar_from_opensim`` a :class:`~iavca.skeleton.posemap.FrameMap`), and attach
    it to the body in the model file (rewritten in place)."""
    import pyvista as pv

    osim_path = Path(osim_path)
    folder = osim_path.parent / GEOMETRY_FOLDER
    frame = avatar_from_opensim
    ground_m = (np.asarray(nodes_mm) - frame.origin_mm) @ frame.rotation / frame.scale  # inverse of FrameMap.points
    model = osim.Model(str(osim_path))
    bodies = model.getBodySet()
    files = {}
    for name, (used, triangles) in bone_surfaces(nodes_mm, tets, node_segment, node_is_bone, segments).items():
        if name not in rest.bodies or not bodies.contains(name):
            log.warning("bone geometry: no body %r in %s; its bones are not shown", name, osim_path.name)
            continue
        rotation, translation = rest.body(name)
        local = (ground_m[used] - translation) @ rotation  # x_body = R^T (x_ground - t)
        surface = pv.PolyData(local, np.hstack([np.full((len(triangles), 1), 3), triangles]).astype(np.int64))
        target = folder / f"{name}.stl"  # STL: Simbody's .vtp reader refuses what VTK writes
        with atomic_outputs(target, overwrite=True) as out:
            surface.save(str(out.path))
        bodies.get(name).attachGeometry(osim.Mesh(target.name))
        files[name] = target
    model.finalizeConnections()
    with atomic_outputs(osim_path, overwrite=True) as out:
        model.printToXML(str(out.path))
    log.info("bone geometry: %d bodies in %s", len(files), folder)
    return BoneGeometry(osim_path, files)
