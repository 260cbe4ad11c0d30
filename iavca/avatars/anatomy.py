"""The internal anatomy of the standard body, placed from its joint centres.

Bones of the report's Figure 7A and nominal organs as closed primitives (tubes and
ellipsoids, :mod:`.primitives`) sized after adult anthropometry (femoral shaft ~28 mm, tibial
~26 mm, humeral ~22 mm, radius/ulna pair ~18 mm; lumbar vertebral bodies ~40 mm wide; organ
sizes of the ICRP 89 reference adults, rounded). :func:`fit` then checks every structure
against the skin (``CLEARANCE_MM``) and against the others (no crossing surfaces) and shrinks
it until it fits. The vertebral column is vertebral bodies and discs alternating along the
spine, each an ellipsoid, with a thin gap of soft tissue between neighbours.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from ..data import package_toml
from ..errors import IavcaError
from .primitives import Ellipsoid, Tube
from .surface import self_intersections

log = logging.getLogger(__name__)

CLEARANCE_MM = 3.0


class AnatomyError(IavcaError):
    """The internal anatomy cannot be placed inside this body."""


def tissue_table() -> dict:
    return package_toml("iavca.avatars", "tissues.toml")


def label_ids() -> dict[str, int]:
    return {v["name"]: int(k) for k, v in tissue_table()["labels"].items()}


#: Skin, subcutaneous fat and muscle: one mesher region, split by depth after meshing.
DEPTH_SPLIT_LABELS = (1, 2, 3)


def mesher_regions(labels: np.ndarray) -> np.ndarray:
    """(M,) labels with the depth split undone (skin and fat back to muscle): the regions whose
    interfaces are real surfaces, for :func:`iavca.smoothing.interface_normals`."""
    return np.where(np.isin(labels, DEPTH_SPLIT_LABELS), DEPTH_SPLIT_LABELS[-1], labels)


@dataclass(frozen=True, eq=False)
class Structure:
    """One closed piece of anatomy: tissue name, primitive, and the structure it lies inside."""

    name: str
    shape: Tube | Ellipsoid
    parent: str | None = None

    def shrunk(self, factor: float, *, ends: tuple[bool, bool] = (True, True)) -> Structure:
        """Smaller by ``factor``: an ellipsoid on every axis; a tube thinner and, if straight,
        with the ``ends`` (start, end) chosen drawn in a little too."""
        s = self.shape
        if isinstance(s, Tube):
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
        half = s.semi_axes.max() if isinstance(s, Ellipsoid) else s.radius + 0.5 * np.ptp(s.points, axis=0).max()
        trial = centre + np.random.default_rng(0).uniform(-half, half, size=(20000, 3))
        ok = s.contains(trial)
        for c in children:
            ok &= ~c.shape.contains(trial)
        if ok.any():
            return trial[np.flatnonzero(ok)[0]]
        raise AnatomyError(f"no point of {self.name} lies outside the structures inside it ({', '.join(c.name for c in children)})")

    def edge_mm(self, edge_mm: float, min_edge_mm: float) -> float:
        """Surface edge length for this structure: ``edge_mm``, finer for thin structures."""
        return float(min(edge_mm, max(min_edge_mm, 0.9 * self.shape.thickness_mm)))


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
    return float(np.abs(band[:, 0]).max()), float(0.5 * (band[:, 2].max() + band[:, 2].min())), float(0.5 * np.ptp(band[:, 2]))


def _deepest(skin: np.ndarray, skin_f: np.ndarray, box: list[tuple[float, float]], step: float = 4.0) -> np.ndarray:
    """The point of a grid over ``box`` ((x0, x1), (y0, y1), (z0, z1)) deepest inside the skin."""
    import pyvista as pv

    axes = [np.arange(lo, hi + 1e-9, step) if hi > lo else np.array([lo]) for lo, hi in box]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    surface = pv.PolyData(skin, np.hstack([np.full((len(skin_f), 1), 3), skin_f]).ravel())
    depth = pv.PolyData(grid).compute_implicit_distance(surface)["implicit_distance"]
    return grid[int(np.argmin(depth))]


def place(joints: dict[str, np.ndarray], heads: dict[str, np.ndarray], skin: np.ndarray, skin_f: np.ndarray) -> list[Structure]:
    """Every structure for a body with these joint centres, rig bone heads and skin (mm)."""
    j = {k: np.asarray(v, float) for k, v in joints.items()}
    up, front = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    out: list[Structure] = []
    for side, s in (("L", "l"), ("R", "r")):
        lateral = np.array([1.0 if side == "L" else -1.0, 0.0, 0.0])
        hip, knee, ankle, mtp = j[f"hip_{s}"], j[f"knee_{s}"], j[f"ankle_{s}"], j[f"mtp_{s}"]
        femur_axis, tibia_axis = _unit(hip - knee), _unit(knee - ankle)
        out.append(Structure(f"Femur_{side}", Tube(np.array([hip, knee + 22.0 * femur_axis]), 14.0)))
        out.append(Structure(f"Tibia_Fibula_{side}", Tube(np.array([knee - 22.0 * tibia_axis, ankle + 20.0 * tibia_axis]), 13.0)))
        out.append(Structure(f"Patella_{side}", Ellipsoid(knee + 36.0 * front + 8.0 * up, np.array([13.0, 15.0, 6.0]))))
        heel = ankle - 36.0 * up - 26.0 * front
        out.append(Structure(f"Foot_bones_{side}", Tube(np.array([heel, ankle - 30.0 * up + 15.0 * front, mtp - 5.0 * up - 10.0 * front]), 9.0)))
        shoulder, elbow, wrist = j[f"shoulder_{s}"], j[f"elbow_{s}"], j[f"wrist_{s}"]
        arm_axis, fore_axis = _unit(shoulder - elbow), _unit(elbow - wrist)
        out.append(Structure(f"Humerus_{side}", Tube(np.array([shoulder, elbow + 20.0 * arm_axis]), 11.0)))
        out.append(Structure(f"Radius_Ulna_{side}", Tube(np.array([elbow - 20.0 * fore_axis, wrist + 14.0 * fore_axis]), 9.0)))
        knuckles = np.mean([heads[f"finger{k}-1.{side}"] for k in (2, 3, 4, 5)], axis=0)
        hand_axis = _unit(wrist - knuckles)
        out.append(Structure(f"Hand_bones_{side}", Tube(np.array([wrist - 14.0 * hand_axis, knuckles + 6.0 * hand_axis]), 7.0)))
        c7 = j["C7_T1"]
        sign = lateral[0]
        sternal = _deepest(skin, skin_f, [tuple(sorted((sign * 15.0, sign * 35.0))), (c7[1] - 45.0, c7[1] - 15.0), (c7[2] + 30.0, c7[2] + 80.0)])
        acromial = _deepest(skin, skin_f, [tuple(sorted((shoulder[0] - sign * 30.0, shoulder[0] - sign * 10.0))), (shoulder[1] + 22.0, shoulder[1] + 34.0),
                                           (shoulder[2] - 10.0, shoulder[2] + 25.0)])
        out.append(Structure(f"Clavicle_{side}", Tube(np.array([sternal, acromial]), 6.0)))
        scapula = np.array([0.55 * shoulder[0], shoulder[1] - 70.0, c7[2] - 55.0])
        out.append(Structure(f"Scapula_{side}", Ellipsoid(scapula, np.array([40.0, 55.0, 7.0]), _frame(up, front - 0.3 * lateral))))
    hips = 0.5 * (j["hip_l"] + j["hip_r"])
    half_hips = 0.5 * abs(j["hip_l"][0] - j["hip_r"][0])
    out.append(Structure("Pelvis", Ellipsoid(hips + 48.0 * up - 15.0 * front, np.array([half_hips - 30.0, 45.0, 50.0]))))
    out.append(Structure("Bladder", Ellipsoid(hips - 10.0 * up + 55.0 * front, np.array([28.0, 22.0, 18.0]))))

    lumbar = [j[k] for k in ("L5_S1", "L4_L5", "L3_L4", "L2_L3", "L1_L2", "T12_L1")]
    thoracic = [j["T12_L1"] + (j["C7_T1"] - j["T12_L1"]) * t for t in np.linspace(0, 1, 13)[1:]]
    cervical = [j["C7_T1"] + (j["C0_C1"] - j["C7_T1"]) * t for t in np.linspace(0, 1, 8)[1:]]
    levels = np.array([*lumbar, *thoracic, *cervical])
    widths = np.array([20.0] * 6 + list(np.linspace(17.0, 12.0, 12)) + list(np.linspace(11.0, 8.0, 7)))
    for k in range(len(levels)):
        below = levels[k] - levels[k - 1] if k else levels[1] - levels[0]
        axis = _unit(below)
        spacing = float(np.linalg.norm(below))
        out.append(Structure("Intervertebral_disc", Ellipsoid(levels[k], np.array([0.9 * widths[k], 0.10 * spacing, 0.8 * widths[k]]), _frame(axis, front))))
        if k + 1 < len(levels):
            upper = levels[k + 1] - levels[k]
            out.append(Structure("Vertebrae", Ellipsoid(0.5 * (levels[k] + levels[k + 1]), np.array([widths[k], 0.29 * np.linalg.norm(upper), 0.85 * widths[k]]), _frame(upper, front))))
    cord = np.array([levels[5], levels[17], levels[-3]]) - front * (widths[[5, 17, -3]] * 0.85 + 8.0)[:, None]
    out.append(Structure("Spinal_cord", Tube(cord, 3.5)))

    limit = half_hips + 60.0
    y_low, y_high = j["T12_L1"][1] + 15.0, j["C7_T1"][1] - 55.0
    hw, zc, hd = _section(skin, 0.5 * (y_low + y_high), limit)
    spine_front = float(max(levels[6:18, 2] + widths[6:18] * 0.85)) + 6.0  # the thoracic bodies' front
    front_skin = zc + hd
    depth = 0.5 * (front_skin - 16.0 - spine_front)
    cage_centre = np.array([0.0, 0.5 * (y_low + y_high), spine_front + depth])
    outer = np.array([hw - 40.0, 0.5 * (y_high - y_low), depth])
    out.append(Structure("Ribs", Ellipsoid(cage_centre, outer)))
    inner = outer - 11.0  # the rib cage is an 11 mm shell around the thoracic cavity
    out.append(Structure("Thoracic_cavity", Ellipsoid(cage_centre, inner), parent="Ribs"))
    for side, sign in (("L", 1.0), ("R", -1.0)):
        out.append(Structure(f"Lung_{side}", Ellipsoid(cage_centre + np.array([sign * 0.52 * inner[0], 0.05 * inner[1], -0.1 * inner[2]]), inner * np.array([0.40, 0.80, 0.70])),
                             parent="Thoracic_cavity"))
    out.append(Structure("Heart", Ellipsoid(cage_centre + np.array([0.05 * inner[0], -0.45 * inner[1], 0.40 * inner[2]]), np.array([0.14 * inner[0], 0.24 * inner[1], 0.30 * inner[2]])),
                         parent="Thoracic_cavity"))
    out.append(Structure("Trachea", Tube(np.array([j["C7_T1"] + 38.0 * front + 25.0 * up, np.array([0.0, y_high + 14.0, cage_centre[2]])]), 7.0)))

    y_ab = 0.5 * (j["L3_L4"][1] + j["T12_L1"][1])
    aw, zab, ad = _section(skin, y_ab, half_hips + 40.0)
    t12 = j["T12_L1"][1]
    out.append(Structure("Liver", Ellipsoid(np.array([-0.38 * aw, t12 - 22.0, zab + 0.25 * ad]), np.array([0.38 * aw, 38.0, 0.45 * ad]))))
    out.append(Structure("Stomach", Ellipsoid(np.array([0.40 * aw, t12 - 25.0, zab + 0.35 * ad]), np.array([0.25 * aw, 32.0, 0.28 * ad]))))
    out.append(Structure("Spleen", Ellipsoid(np.array([0.62 * aw, t12 + 5.0, zab - 0.25 * ad]), np.array([0.10 * aw, 30.0, 0.14 * ad]))))
    out.append(Structure("Pancreas", Ellipsoid(np.array([0.12 * aw, j["L2_L3"][1] - 5.0, zab + 0.10 * ad]), np.array([0.22 * aw, 10.0, 0.09 * ad]))))
    for side, sign in (("L", 1.0), ("R", -1.0)):
        out.append(Structure(f"Kidney_{side}", Ellipsoid(np.array([sign * 0.45 * aw, j["L2_L3"][1], zab - 0.45 * ad]), np.array([0.11 * aw, 45.0, 0.14 * ad]))))
    gut_top, gut_bottom = j["L2_L3"][1] - 40.0, hips[1] + 70.0
    out.append(Structure("Intestines", Ellipsoid(np.array([0.0, 0.5 * (gut_top + gut_bottom), zab + 0.35 * ad]), np.array([0.55 * aw, 0.5 * (gut_top - gut_bottom), 0.35 * ad]))))

    c0 = j["C0_C1"]
    crown = float(skin[:, 1].max())
    sw, zs, sd = _section(skin, 0.5 * (c0[1] + crown) + 20.0, 200.0)
    skull_centre = np.array([0.0, 0.5 * (c0[1] + crown) + 22.0, zs - 5.0])
    skull = np.array([sw - 12.0, 0.5 * (crown - c0[1]) - 40.0, sd - 14.0])
    out.append(Structure("Skull", Ellipsoid(skull_centre, skull)))
    out.append(Structure("Brain", Ellipsoid(skull_centre + np.array([0.0, 6.0, -4.0]), skull - 12.0), parent="Skull"))
    # the mandible is a short bar across the deepest point of the chin; the teeth sit at the
    # deepest point between the mouth and the skull base
    jaw = _deepest(skin, skin_f, [(0.0, 0.0), (c0[1] - 60.0, c0[1] - 5.0), (c0[2] + 35.0, c0[2] + 120.0)])
    mandible = np.array([jaw + np.array([-0.25 * sw, 6.0, -12.0]), jaw, jaw + np.array([0.25 * sw, 6.0, -12.0])])
    out.append(Structure("Mandible", Tube(mandible, 6.0)))
    teeth = _deepest(skin, skin_f, [(0.0, 0.0), (jaw[1] + 8.0, c0[1] + 15.0), (c0[2] + 25.0, c0[2] + 110.0)])
    out.append(Structure("Teeth", Ellipsoid(teeth, np.array([16.0, 5.0, 9.0]))))
    return out


def _ends_hit(shape: Tube | Ellipsoid, points: np.ndarray) -> tuple[bool, bool]:
    """Which round end caps of a tube (start, end) any of ``points`` lie on."""
    if not isinstance(shape, Tube):
        return (True, True)
    a, b = shape.points[0], shape.points[1]
    c, d = shape.points[-2], shape.points[-1]
    return bool(np.any((points - a) @ (b - a) < 0)), bool(np.any((points - d) @ (d - c) > 0))


def _size(shape: Tube | Ellipsoid) -> float:
    """A rough volume, to shrink the smaller of two crossing structures."""
    if isinstance(shape, Ellipsoid):
        return float(np.prod(shape.semi_axes))
    length = float(np.linalg.norm(np.diff(shape.points, axis=0), axis=1).sum())
    return shape.radius**2 * (length + shape.radius)


def fit(structures: list[Structure], skin_v: np.ndarray, skin_f: np.ndarray, *, edge_mm: float, min_edge_mm: float | None = None,
        rounds: int = 25) -> list[tuple[Structure, np.ndarray, np.ndarray]]:
    """Shrink structures until each lies ``CLEARANCE_MM`` inside the skin and no two surfaces
    cross; returns (structure, vertices, triangles) for each kept one. Surfaces have edges of
    ``edge_mm``, down to ``min_edge_mm`` (default a third of it) on thin structures."""
    min_edge_mm = edge_mm / 3.0 if min_edge_mm is None else min_edge_mm
    import pyvista as pv

    skin = pv.PolyData(skin_v, np.hstack([np.full((len(skin_f), 1), 3), skin_f]).ravel())
    current = list(structures)
    made: dict[Structure, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(rounds):
        for s in current:  # a structure's surface is made again only when it was shrunk
            if s not in made:
                made[s] = s.shape.surface(s.edge_mm(edge_mm, min_edge_mm))
        surfaces = [made[s] for s in current]
        changed = False
        for k, (s, (v, f)) in enumerate(zip(current, surfaces)):
            d = pv.PolyData(v).compute_implicit_distance(skin)["implicit_distance"]
            if d.max() > -CLEARANCE_MM:
                log.debug("round %d: %s is %.1f mm from the skin", _, s.name, -d.max())
                if pv.PolyData(s.seed()[None]).compute_implicit_distance(skin)["implicit_distance"][0] > -CLEARANCE_MM:
                    raise AnatomyError(f"{s.name} is placed outside the skin (its centre {np.round(s.seed(), 1).tolist()} mm)")
                # a bone end is a joint's geometry (femoral condyles, distal tibia): a tube that
                # comes too close to the skin along its shaft only gets thinner
                current[k] = s.shrunk(0.9, ends=_ends_hit(s.shape, v[d > -CLEARANCE_MM]))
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
            current[k] = current[k].shrunk(0.9)
    raise AnatomyError(f"the anatomy does not fit after {rounds} rounds of shrinking (last changed: "
                       f"{', '.join(sorted({s.name for s, o in zip(current, structures) if s is not o}))})")
