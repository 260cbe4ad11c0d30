"""The internal anatomy of the standard body, placed from its joint centres.

Bones of the report's Figure 7A and nominal organs as closed primitives (tubes, tapered tubes
and ellipsoids, :mod:`.primitives`) sized after adult anthropometry: the limb bones of
``bones.toml`` (femur with its head around the hip centre, humerus with its head around the
shoulder centre, the foot bones from heel to metatarsal heads, a flat ellipsoid over the palm;
shafts of femur ~28 mm, tibia ~26 mm, humerus ~22 mm, radius/ulna pair ~18 mm), lumbar
vertebral bodies ~40 mm wide, organ sizes of the ICRP 89 reference adults, rounded. :func:`fit`
then checks every structure against the skin (``CLEARANCE_MM``) and against the others (no
crossing surfaces) and shrinks it until it fits. The vertebral column is vertebral bodies and
discs alternating along the spine, each an ellipsoid, with a thin gap of soft tissue between
neighbours."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from ..data import package_toml
from ..errors import IavcaError, InputError
from .bodies import enclosed_volume_mm3
from .packing import SkinDepth, Space, largest_ellipsoid
from .primitives import Ellipsoid, Tube
from .surface import polydata, self_intersections
from .tissues import labels_only_tissues

log = logging.getLogger(__name__)

#: Every structure's surface at least this far inside the skin (:func:`fit`'s default; a coarse
#: mesh asks for more, ``resolutions.toml``).
CLEARANCE_MM = 3.0
#: Half heights of the vertebral bodies and of the discs, in level spacings (soft tissue between:
#: discs are surfaces, so that each is one piece, found by the joint-centre and part rules).
VERTEBRA_HALF_HEIGHT = 0.29
DISC_HALF_HEIGHT = 0.09  # 0.10 left a cervical disc 0.49 mm from its vertebra (a needle between)
#: The spinal cord's axis behind the vertebral bodies' back at T12/L1, C7/T1 and C4 (mm): the
#: canal between (the back of the standard body is only ~21 mm behind the T12 body).
CORD_BEHIND_BODIES_MM = (8.5, 10.0, 8.0)
#: Chest wall (skin, fat, pectoral and serratus muscles) outside the ribs, and how much more of
#: it the flanks get (latissimus dorsi and serratus; room for the arm's soft tissue when the arm
#: is lowered from the rest pose against the chest).
RIB_CAGE_CLEARANCE_MM = 15.0
LATERAL_CHEST_WALL_MM = 10.0
#: Thickness of the rib layer around each lung (at least the resolution's ``min_layer_mm``).
RIB_SHELL_MM = 9.0
#: The hemithoraces keep this far from the mid-sagittal plane (the mediastinum between them).
MEDIASTINUM_HALF_WIDTH_MM = 28.0
#: Share of each semi-axis of the mediastinum taken by the heart, and the mediastinum's largest
#: volume (the heart of the ICRP 89 reference adults, 0.33 / 0.25 kg plus 0.5 / 0.37 kg of
#: blood, is about 0.7 L).
HEART_FILL = 0.9
MEDIASTINUM_MAX_MM3 = 1.1e6
#: Scalp over the cranium, the cranium's lowest point above the C0/C1 centre, cranial bone.
SCALP_MM = 6.0
SKULL_BASE_ABOVE_C0_MM = 12.0
SKULL_BONE_MM = 8.0  # at least the resolution's ``min_layer_mm``
#: Abdominal wall (skin, fat, muscle) in front of the abdominal organs.
ABDOMINAL_WALL_MM = 18.0
#: The body volume the reference organ sizes of ``abdomen.toml`` are for (mm^3).
REFERENCE_BODY_MM3 = 70e6
_UP, _FRONT = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])


class AnatomyError(IavcaError):
    """The internal anatomy cannot be placed inside this body."""


def label_regions(
    labels: np.ndarray,
    centroids_mm: np.ndarray,
    structures: list[Structure],
    soft_label: int,
    *,
    also: tuple[str, ...] = (),
    min_radius_mm: float = 0.0,
) -> np.ndarray:
    """(M,) labels with the ``soft_label`` elements whose centroid (M, 3) lies inside a
    structure of a labels-only tissue (:func:`labels_only_tissues` of ``also``) given that
    tissue; other structures are ignored. A tube's radius and an ellipsoid's semi-axes count as
    at least ``min_radius_mm`` (a coarse mesh's elements must have their centroid inside)."""
    ids = labels_only_tissues(also)
    out = labels.copy()
    for r in structures:
        if r.name in ids:
            out[(out == soft_label) & _at_least(r.shape, min_radius_mm).contains(centroids_mm)] = ids[r.name]
    return out


def _at_least(shape, radius_mm: float):
    """``shape`` with its radius (tube) or semi-axes (ellipsoid) at least ``radius_mm``."""
    if isinstance(shape, Tube):
        return replace(shape, radius=np.maximum(shape.radius, radius_mm))
    if isinstance(shape, Ellipsoid):
        return replace(shape, semi_axes=np.maximum(shape.semi_axes, radius_mm))
    return shape


@dataclass(frozen=True, eq=False)
class Structure:
    """One closed piece of anatomy: tissue name, primitive, and the structure it lies inside.

    ``layer_mm``: the thinnest layer of tissue the surface bounds (a shell of bone around a
    cavity), which sets its edge length like a thin structure's thickness does. A structure of
    a :func:`labels_only_tissues` tissue has no mesher surface: :func:`label_regions` labels the
    soft elements inside it after meshing.
    """

    name: str
    shape: Tube | Ellipsoid
    parent: str | None = None
    layer_mm: float | None = None

    def shrunk(
        self, factor: float, *, ends: tuple[bool, bool] = (True, True), near: np.ndarray | None = None
    ) -> Structure:
        """Smaller by ``factor``: an ellipsoid on every axis; a tube thinner and, if straight,
        with the ``ends`` (start, end) chosen drawn in a little too; a tapered tube (a radius
        per point) thinner only at its points nearest to ``near`` (P, 3) mm when given (its
        head where the head is too close to the skin, not the whole bone)."""
        s = self.shape
        if isinstance(s, Tube):
            radii = s.radii
            if near is not None and np.ptp(radii) > 0:
                thinner = radii.copy()
                thinner[np.argmin(np.linalg.norm(near[:, None] - s.points[None], axis=2), axis=1)] *= factor
                return replace(self, shape=Tube(s.points, thinner))
            if len(s.points) != 2 or not any(ends):
                return replace(self, shape=Tube(s.points, s.radius * factor))
            middle = s.points.mean(axis=0)
            drawn = middle + (s.points - middle) * (0.5 + 0.5 * factor)
            points = np.where(np.array(ends)[:, None], drawn, s.points)
            return replace(self, shape=Tube(points, s.radius * factor))
        return replace(self, shape=Ellipsoid(s.centre, s.semi_axes * factor, s.axes))

    def seed(self, children: list[Structure] = ()) -> np.ndarray:
        """A point inside the structure and outside ``children`` (the structures it holds), for
        the mesher's region attribute."""
        s = self.shape
        centre = s.centre if isinstance(s, Ellipsoid) else s.centre()
        if not children:
            return centre
        half = s.semi_axes.max() if isinstance(s, Ellipsoid) else s.radii.max() + 0.5 * np.ptp(s.points, axis=0).max()
        trial = centre + np.random.default_rng(0).uniform(-half, half, size=(20000, 3))
        ok = s.contains(trial)
        for c in children:
            ok &= ~c.shape.contains(trial)
        if ok.any():
            return trial[np.flatnonzero(ok)[0]]
        raise AnatomyError(
            f"no point of {self.name} lies outside the structures inside it ({', '.join(c.name for c in children)})"
        )

    def edge_mm(self, edge_mm: float, min_edge_mm: float) -> float:
        """Surface edge length for this structure: ``edge_mm``, finer for thin structures and
        thin layers."""
        thin = min(self.shape.thickness_mm, self.layer_mm or np.inf)
        return float(min(edge_mm, max(min_edge_mm, 0.9 * thin)))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame(y_axis: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """Columns (x, y, z) of an orthonormal frame whose y is ``y_axis``."""
    y = _unit(y_axis)
    z = _unit(z_hint - (z_hint @ y) * y)
    return np.column_stack([np.cross(y, z), y, z])


def _section(skin: np.ndarray, y: float, half_width_limit: float) -> tuple[float, float, float]:
    """(half width, centre z, half depth) of the skin's cross-section at height y (|x| limited)."""
    band = skin[(np.abs(skin[:, 1] - y) < 12.0) & (np.abs(skin[:, 0]) < half_width_limit)]
    return (
        float(np.abs(band[:, 0]).max()),
        float(0.5 * (band[:, 2].max() + band[:, 2].min())),
        float(0.5 * np.ptp(band[:, 2])),
    )


def _deepest(skin: np.ndarray, skin_f: np.ndarray, box: list[tuple[float, float]], step: float = 4.0) -> np.ndarray:
    """The point of a grid over ``box`` ((x0, x1), (y0, y1), (z0, z1)) deepest inside the skin."""
    import pyvista as pv

    axes = [np.arange(lo, hi + 1e-9, step) if hi > lo else np.array([lo]) for lo, hi in box]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    surface = polydata(skin, skin_f)
    depth = pv.PolyData(grid).compute_implicit_distance(surface)["implicit_distance"]
    return grid[int(np.argmin(depth))]


def _long_bone(j: dict[str, np.ndarray], s: str, bone: dict, name: str = "") -> Tube:
    """A long bone of ``bones.toml`` (its ``joints`` and ``points``) on side ``s`` ("l"/"r")."""
    joints = bone.get("joints", ())
    where = dict(path="iavca/avatars/bones.toml", field=f"long.{name}")
    if len(joints) != 2 or any(f"{k}_{s}" not in j for k in joints):
        raise InputError(
            "a long bone needs two joint centres of the rig",
            **where,
            expected="joints = [two of hip, knee, ankle, shoulder, elbow, wrist]",
            actual=str(joints),
        )
    if len(bone.get("points", ())) < 2 or any(len(p) != 3 or p[0] not in joints or p[2] <= 0 for p in bone["points"]):
        raise InputError(
            "a long bone's points are [joint, mm, radius_mm]",
            **where,
            expected=f"at least two, each from {' or '.join(joints)} with a positive radius",
            actual=str(bone.get("points")),
        )
    first, second = (j[f"{k}_{s}"] for k in joints)
    towards = {joints[0]: _unit(second - first), joints[1]: _unit(first - second)}
    origin = {joints[0]: first, joints[1]: second}
    points = np.array([origin[joint] + mm * towards[joint] for joint, mm, _ in bone["points"]])
    return Tube(points, np.array([r for _, _, r in bone["points"]], float))


def _palm(wrist: np.ndarray, heads: dict[str, np.ndarray], side: str, hand: dict) -> Ellipsoid:
    """The carpals and metacarpals: a flat ellipsoid over the palm (``bones.toml``'s ``hand``)."""
    knuckles = np.mean([heads[f"finger{k}-1.{side}"] for k in (2, 3, 4, 5)], axis=0)
    width = heads[f"finger2-1.{side}"] - heads[f"finger5-1.{side}"]
    frame = _frame(knuckles - wrist, width)
    semi = np.array(
        [hand["thick_mm"], hand["long"] * np.linalg.norm(knuckles - wrist), hand["wide"] * np.linalg.norm(width)]
    )
    return Ellipsoid(wrist + hand["at"] * (knuckles - wrist), semi, frame)


def _malleoli(ankle: np.ndarray, forward: np.ndarray, lateral: np.ndarray, malleoli: dict) -> list[Ellipsoid]:
    """The medial and lateral malleoli (``bones.toml``'s ``malleoli``) in the ankle's frame:
    across (towards ``lateral``, square to the foot's ``forward``), up, forward."""
    across = _unit(np.cross(_UP, forward))  # a right-handed frame (outward surfaces) on both sides
    frame = np.column_stack([across, _UP, forward])
    side = np.array([np.sign(across @ lateral), 1.0, 1.0])
    return [
        Ellipsoid(
            ankle + frame @ (side * np.asarray(malleoli[k]["at"], float)),
            np.asarray(malleoli[k]["semi_axes"], float),
            frame,
        )
        for k in ("medial", "lateral")
    ]


def _with_knee_space(long: dict, min_space_mm: float) -> dict:
    """``bones.toml``'s long bones with the tibia's points measured from the knee moved down so
    that its plateau lies at least ``min_space_mm`` below the femoral condyles (the femur's
    round end at the knee centre)."""
    condyles = [r for joint, mm, r in long["Femur"]["points"] if joint == "knee" and mm == 0]
    joint, mm, radius = long["Tibia_Fibula"]["points"][0]
    if not condyles or joint != "knee":
        return long
    shift = max(0.0, min_space_mm - (mm - radius - condyles[0]))
    tibia = {
        **long["Tibia_Fibula"],
        "points": [[j, d + shift if j == "knee" else d, r] for j, d, r in long["Tibia_Fibula"]["points"]],
    }
    return {**long, "Tibia_Fibula": tibia}


def place(
    joints: dict[str, np.ndarray],
    heads: dict[str, np.ndarray],
    skin: np.ndarray,
    skin_f: np.ndarray,
    *,
    min_layer_mm: float = 0.0,
    min_knee_space_mm: float = 0.0,
) -> list[Structure]:
    """Every structure for a body with these joint centres, rig bone heads and skin (mm); bone
    shells (ribs, cranium) are at least ``min_layer_mm`` thick and the tibial plateau at least
    ``min_knee_space_mm`` below the femoral condyles (a coarse mesh needs both more than the
    anatomy: its elements must fit between the bones)."""
    j = {k: np.asarray(v, float) for k, v in joints.items()}
    up, front = _UP, _FRONT
    out: list[Structure] = []
    bones = package_toml("iavca.avatars", "bones.toml")
    bones = {**bones, "long": _with_knee_space(bones["long"], min_knee_space_mm)}
    for side, s in (("L", "l"), ("R", "r")):
        lateral = np.array([1.0 if side == "L" else -1.0, 0.0, 0.0])
        for name, bone in bones["long"].items():
            out.append(Structure(f"{name}_{side}", _long_bone(j, s, bone, name)))
        knee, ankle, mtp = j[f"knee_{s}"], j[f"ankle_{s}"], j[f"mtp_{s}"]
        out.append(Structure(f"Patella_{side}", Ellipsoid(knee + 36.0 * front + 8.0 * up, np.array([13.0, 15.0, 6.0]))))
        forward = _unit((mtp - ankle) * np.array([1.0, 0.0, 1.0]))
        foot = np.array(bones["foot"]["points"], float)
        out.append(Structure(f"Foot_bones_{side}", Tube(ankle + foot[:, :1] * forward + foot[:, 1:2] * up, foot[:, 2])))
        out += [Structure(f"Tibia_Fibula_{side}", m) for m in _malleoli(ankle, forward, lateral, bones["malleoli"])]
        out.append(Structure(f"Hand_bones_{side}", _palm(j[f"wrist_{s}"], heads, side, bones["hand"])))
        shoulder = j[f"shoulder_{s}"]
        c7 = j["C7_T1"]
        sign = lateral[0]
        sternal = _deepest(
            skin,
            skin_f,
            [tuple(sorted((sign * 15.0, sign * 35.0))), (c7[1] - 45.0, c7[1] - 15.0), (c7[2] + 30.0, c7[2] + 80.0)],
        )
        acromial = _deepest(
            skin,
            skin_f,
            [
                tuple(sorted((shoulder[0] - sign * 30.0, shoulder[0] - sign * 10.0))),
                (shoulder[1] + 22.0, shoulder[1] + 34.0),
                (shoulder[2] - 10.0, shoulder[2] + 25.0),
            ],
        )
        out.append(Structure(f"Clavicle_{side}", Tube(np.array([sternal, acromial]), 6.0)))
        scapula = np.array([0.55 * shoulder[0], shoulder[1] - 70.0, c7[2] - 55.0])
        out.append(
            Structure(
                f"Scapula_{side}", Ellipsoid(scapula, np.array([40.0, 55.0, 7.0]), _frame(up, front - 0.3 * lateral))
            )
        )
    hips = 0.5 * (j["hip_l"] + j["hip_r"])
    half_hips = 0.5 * abs(j["hip_l"][0] - j["hip_r"][0])
    out.append(
        Structure("Pelvis", Ellipsoid(hips + 48.0 * up - 15.0 * front, np.array([half_hips - 30.0, 45.0, 50.0])))
    )
    out.append(Structure("Bladder", Ellipsoid(hips - 5.0 * up + 62.0 * front, np.array([38.0, 28.0, 30.0]))))

    lumbar = [j[k] for k in ("L5_S1", "L4_L5", "L3_L4", "L2_L3", "L1_L2", "T12_L1")]
    thoracic = [j["T12_L1"] + (j["C7_T1"] - j["T12_L1"]) * t for t in np.linspace(0, 1, 13)[1:]]
    cervical = [j["C7_T1"] + (j["C0_C1"] - j["C7_T1"]) * t for t in np.linspace(0, 1, 8)[1:]]
    levels = np.array([*lumbar, *thoracic, *cervical])
    widths = np.array([20.0] * 6 + list(np.linspace(17.0, 12.0, 12)) + list(np.linspace(11.0, 8.0, 7)))
    for k in range(len(levels)):
        below = levels[k] - levels[k - 1] if k else levels[1] - levels[0]
        axis = _unit(below)
        spacing = float(np.linalg.norm(below))
        out.append(
            Structure(
                "Intervertebral_disc",
                Ellipsoid(
                    levels[k],
                    np.array([0.9 * widths[k], DISC_HALF_HEIGHT * spacing, 0.8 * widths[k]]),
                    _frame(axis, front),
                ),
            )
        )
        if k + 1 < len(levels):
            upper = levels[k + 1] - levels[k]
            out.append(
                Structure(
                    "Vertebrae",
                    Ellipsoid(
                        0.5 * (levels[k] + levels[k + 1]),
                        np.array([widths[k], VERTEBRA_HALF_HEIGHT * np.linalg.norm(upper), 0.85 * widths[k]]),
                        _frame(upper, front),
                    ),
                )
            )
    cord = (
        np.array([levels[5], levels[17], levels[-3]])
        - front * (widths[[5, 17, -3]] * 0.85 + np.array(CORD_BEHIND_BODIES_MM))[:, None]
    )
    out.append(Structure("Spinal_cord", Tube(cord, 4.0)))  # ~8 mm across (the cord, not its canal)

    body_scale = (enclosed_volume_mm3(skin, skin_f) / REFERENCE_BODY_MM3) ** (1.0 / 3.0)
    surface = SkinDepth(skin, skin_f, (j["hip_l"][1], float(skin[:, 1].max())), half_width_mm=half_hips + 90.0)
    spine = tuple(s.shape for s in out if s.name in ("Vertebrae", "Intervertebral_disc", "Spinal_cord"))
    girdle = tuple(s.shape for s in out if s.name.startswith(("Scapula", "Clavicle", "Humerus")))
    out += _thorax(j, surface, spine, girdle, max(RIB_SHELL_MM, min_layer_mm))
    thorax = tuple(s.shape for s in out if s.name in ("Ribs", "Heart"))
    out += _abdomen(
        j, surface, spine + thorax + tuple(s.shape for s in out if s.name in ("Pelvis", "Bladder")), body_scale
    )

    c0 = j["C0_C1"]
    crown = float(skin[:, 1].max())
    sw, zs, sd = _section(skin, 0.5 * (c0[1] + crown) + 20.0, 200.0)
    # the mandible is a short bar across the deepest point of the chin; the teeth sit at the
    # deepest point between the mouth and the skull base
    jaw = _deepest(skin, skin_f, [(0.0, 0.0), (c0[1] - 60.0, c0[1] - 5.0), (c0[2] + 35.0, c0[2] + 120.0)])
    mandible = Structure(
        "Mandible",
        Tube(np.array([jaw + np.array([-0.25 * sw, 6.0, -12.0]), jaw, jaw + np.array([0.25 * sw, 6.0, -12.0])]), 6.0),
    )
    teeth = _deepest(skin, skin_f, [(0.0, 0.0), (jaw[1] + 8.0, c0[1] + 15.0), (c0[2] + 25.0, c0[2] + 110.0)])
    teeth = Structure("Teeth", Ellipsoid(teeth, np.array([16.0, 5.0, 9.0])))
    # the cranium: the largest ellipsoid under the scalp above the skull base, clear of the jaw
    space = Space(
        surface,
        SCALP_MM,
        (*spine, mandible.shape, teeth.shape),
        box=(None, (c0[1] + SKULL_BASE_ABOVE_C0_MM, np.inf), None),
    )
    skull = _required(largest_ellipsoid(space), "Skull")
    bone_mm = max(SKULL_BONE_MM, min_layer_mm)
    out.append(Structure("Skull", skull, layer_mm=bone_mm))
    out.append(
        Structure(
            "Brain", Ellipsoid(skull.centre, skull.semi_axes - bone_mm, skull.axes), parent="Skull", layer_mm=bone_mm
        )
    )
    out += [mandible, teeth]
    return out


def _required(shape: Ellipsoid | None, name: str) -> Ellipsoid:
    if shape is None:
        raise AnatomyError(f"there is no room for {name} in this body")
    return shape


def _thorax(
    j: dict[str, np.ndarray], surface: SkinDepth, spine: tuple, girdle: tuple, shell_mm: float
) -> list[Structure]:
    """Each hemithorax is the largest ellipsoid lateral of the mediastinum, between the
    diaphragm (below T12/L1) and the thoracic inlet (below C7/T1), clear of the spine and the
    shoulder girdle and ``RIB_CAGE_CLEARANCE_MM`` under the skin (``LATERAL_CHEST_WALL_MM``
    more at the flank): its outer ``shell_mm`` are the ribs, the lung fills the rest. The
    mediastinum, the largest ellipsoid between the two in front of the spine, is soft tissue
    (``Thoracic_cavity``, labels only) around the heart."""
    t12, c7 = j["T12_L1"], j["C7_T1"]
    y_box = (t12[1] - 20.0, c7[1] - 35.0)
    space = Space(
        surface,
        RIB_CAGE_CLEARANCE_MM,
        (*spine, *girdle),
        box=((MEDIASTINUM_HALF_WIDTH_MM, np.inf), y_box, None),
        lateral_mm=LATERAL_CHEST_WALL_MM,
    )
    left = _required(largest_ellipsoid(space), "Ribs")
    out: list[Structure] = []
    for sign, lung in ((1.0, "Lung_L"), (-1.0, "Lung_R")):
        side = Ellipsoid(left.centre * np.array([sign, 1.0, 1.0]), left.semi_axes, left.axes)
        out.append(Structure("Ribs", side, layer_mm=shell_mm))
        out.append(
            Structure(
                lung, Ellipsoid(side.centre, side.semi_axes - shell_mm, side.axes), parent="Ribs", layer_mm=shell_mm
            )
        )
    ribs = tuple(s.shape for s in out if s.name == "Ribs")
    space = Space(surface, RIB_CAGE_CLEARANCE_MM, (*spine, *girdle, *ribs), box=(None, y_box, None))
    mediastinum = _required(largest_ellipsoid(space, volume_cap_mm3=MEDIASTINUM_MAX_MM3), "Heart")
    out.append(Structure("Thoracic_cavity", mediastinum))  # a labels-only tissue
    out.append(Structure("Heart", Ellipsoid(mediastinum.centre, mediastinum.semi_axes * HEART_FILL, mediastinum.axes)))
    out.append(
        Structure(
            "Trachea",
            Tube(
                np.array([c7 + 38.0 * _FRONT + 25.0 * _UP, np.array([0.0, y_box[1] + 14.0, mediastinum.centre[2]])]),
                7.0,
            ),
        )
    )
    return out


def _abdomen(j: dict[str, np.ndarray], surface: SkinDepth, placed: tuple, scale: float) -> list[Structure]:
    """The kidneys of reference size (``abdomen.toml``, scaled by the body's size) at their
    level; then liver, spleen, stomach, pancreas and intestines, each the largest ellipsoid of at
    most its reference volume in its box, ``ABDOMINAL_WALL_MM`` under the skin, clear of what is
    already placed."""
    table = package_toml("iavca.avatars", "abdomen.toml")
    level = {k: float(j[k][1]) for k in ("T12_L1", "L1_L2", "L2_L3", "L3_L4")}
    spine_z = float(j["L2_L3"][2])
    out: list[Structure] = []
    for name, organ in table["fixed"].items():
        centre = np.array([organ["x_mm"], level[organ["level"]] + organ["dy_mm"], spine_z + organ["dz_mm"]])
        out.append(Structure(name, Ellipsoid(centre, np.array(organ["semi_axes_mm"]) * scale)))
    hips_y = 0.5 * (j["hip_l"][1] + j["hip_r"][1])
    for name, organ in table["largest"].items():
        avoid = placed + tuple(s.shape for s in out)
        top = level[organ["top"]] + organ.get("top_dy_mm", 0.0)
        bottom = (
            level[organ["bottom"]] + organ.get("bottom_dy_mm", 0.0)
            if "bottom" in organ
            else hips_y + organ["bottom_above_hips_mm"]
        )
        box = (
            tuple(organ["x_range_mm"]),
            (bottom, top),
            (spine_z + organ["z_min_mm"], spine_z + organ.get("z_max_mm", np.inf)),
        )
        shape = largest_ellipsoid(
            Space(surface, ABDOMINAL_WALL_MM, avoid, box=box),
            tilt=False,
            volume_cap_mm3=organ["volume_l"] * 1e6 * scale**3,
        )
        out.append(Structure(name, _required(shape, name)))
    return out


def _ends_hit(shape: Tube | Ellipsoid, points: np.ndarray) -> tuple[bool, bool]:
    """Which round end caps of a tube (start, end) any of ``points`` lie on."""
    if not isinstance(shape, Tube):
        return (True, True)
    a, b = shape.points[0], shape.points[1]
    c, d = shape.points[-2], shape.points[-1]
    return bool(np.any((points - a) @ (b - a) < 0)), bool(np.any((points - d) @ (d - c) > 0))


def _along(points: np.ndarray, step_mm: float) -> np.ndarray:
    """Points every ``step_mm`` along a polyline (k, 3)."""
    out = [
        np.linspace(a, b, max(2, int(np.ceil(np.linalg.norm(b - a) / step_mm)) + 1))
        for a, b in zip(points[:-1], points[1:])
    ]
    return np.vstack(out)


def _size(shape: Tube | Ellipsoid) -> float:
    """A rough volume, to shrink the smaller of two crossing structures."""
    if isinstance(shape, Ellipsoid):
        return float(np.prod(shape.semi_axes))
    length = float(np.linalg.norm(np.diff(shape.points, axis=0), axis=1).sum())
    radius = float(shape.radii.mean())
    return radius**2 * (length + radius)


def fit(
    structures: list[Structure],
    skin_v: np.ndarray,
    skin_f: np.ndarray,
    *,
    edge_mm: float,
    min_edge_mm: float | None = None,
    clearance_mm: float = CLEARANCE_MM,
    rounds: int = 25,
) -> list[tuple[Structure, np.ndarray, np.ndarray]]:
    """Shrink structures until each lies ``clearance_mm`` inside the skin (half its core's depth where
    the body is thinner, at least ``CLEARANCE_MM``) and no two surfaces
    cross; returns (structure, vertices, triangles) for each kept one. Surfaces have edges of
    ``edge_mm``, down to ``min_edge_mm`` (default a third of it) on thin structures."""
    min_edge_mm = edge_mm / 3.0 if min_edge_mm is None else min_edge_mm
    import pyvista as pv

    skin = polydata(skin_v, skin_f)
    current = list(structures)
    # where the body is thin (a tube's axis or an ellipsoid's centre less than twice the
    # clearance deep) a structure keeps half its core's depth, at least CLEARANCE_MM
    cores = [
        s.shape.centre[None] if isinstance(s.shape, Ellipsoid) else _along(s.shape.points, 2.0) for s in structures
    ]
    core_depth = [-float(pv.PolyData(c).compute_implicit_distance(skin)["implicit_distance"].max()) for c in cores]
    clearance = [min(clearance_mm, max(CLEARANCE_MM, 0.5 * d)) for d in core_depth]
    made: dict[Structure, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(rounds):
        for s in current:  # a structure's surface is made again only when it was shrunk
            if s not in made:
                made[s] = s.shape.surface(s.edge_mm(edge_mm, min_edge_mm))
        surfaces = [made[s] for s in current]
        changed = False
        for k, (s, (v, _faces)) in enumerate(zip(current, surfaces)):
            d = pv.PolyData(v).compute_implicit_distance(skin)["implicit_distance"]
            if d.max() > -clearance[k]:
                log.debug("round %d: %s is %.1f mm from the skin", _, s.name, -d.max())
                if pv.PolyData(s.seed()[None]).compute_implicit_distance(skin)["implicit_distance"][0] > -clearance[k]:
                    raise AnatomyError(
                        f"{s.name} is placed outside the skin (its centre {np.round(s.seed(), 1).tolist()} mm)"
                    )
                # a bone end is a joint's geometry (femoral condyles, distal tibia): a tube that
                # comes too close to the skin along its shaft only gets thinner
                close = v[d > -clearance[k]]
                current[k] = s.shrunk(0.9, ends=_ends_hit(s.shape, close), near=close)
                for c, child in enumerate(current):  # what lies inside shrinks with it
                    if child.parent == s.name:
                        current[c] = child.shrunk(0.9)
                changed = True
        if changed:
            continue
        offsets = np.cumsum([0] + [len(v) for v, _ in surfaces])
        v_all = np.vstack([v for v, _ in surfaces])
        f_all = np.vstack([f + o for (_, f), o in zip(surfaces, offsets)])
        owner = np.repeat(np.arange(len(surfaces)), [len(f) for _, f in surfaces])
        bad = self_intersections(v_all, f_all)
        if not len(bad):
            return [(s, v, f) for s, (v, f) in zip(current, surfaces)]
        for a, b in {tuple(sorted((owner[i], owner[j]))) for i, j in bad}:
            if a == b:
                continue
            k = a if _size(current[a].shape) < _size(current[b].shape) else b
            log.debug("round %d: %s crosses %s: %s shrinks", _, current[a].name, current[b].name, current[k].name)
            current[k] = current[k].shrunk(0.9)
    raise AnatomyError(
        f"the anatomy does not fit after {rounds} rounds of shrinking (last changed: "
        f"{', '.join(sorted({s.name for s, o in zip(current, structures) if s is not o}))})"
    )
