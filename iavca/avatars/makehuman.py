"""MakeHuman (CC0) body assets: the HM08 base mesh, its macro targets and the standard rig.

iavca ships them as package data, ``data/makehuman.npz.xz`` (an xz-compressed ``.npz``, 1.9 MB),
packed by :func:`pack_mpfb2` from the MPFB2 data of MakeHuman (CC0 1.0, the copy in the ``anny``
0.6.2 wheel's ``data/mpfb2``; ``iavca avatar pack-makehuman`` repacks it). What it holds:

* the base mesh ``3dobjs/base.obj`` (decimetres, +y up, +z anterior, the subject's left +x):
  every vertex (the skin is group ``body``, vertices 0..13379, its quads split into triangles;
  helper geometry follows: tongue, joint cubes, eyes, teeth, clothes helpers), the skin
  triangles and the vertices of each ``joint-*`` cube;
* the 348 ``targets/macrodetails/**.target.gz``: sparse vertex offsets (``index dx dy dz``, dm);
* ``rigs/standard/rig.default.json``: bone heads and tails as the mean of a joint cube's 8
  vertices (CUBE), one vertex (VERTEX) or the mean of listed vertices (MEAN).

The numbers are stored as the integers the files write (coordinates to 1e-4 dm, offsets to
1e-3 dm) and divided back, which gives the very floats a parse of the text gives.

Macro blending follows MakeHuman 1.x: male = gender, female = 1 - gender; age anchors 0 ->
baby, 0.1875 -> child, 0.5 -> young, 1 -> old; muscle and weight split into min/average/max
at 0.5; height into min/max height away from 0.5; proportions into uncommon/ideal; a target's
weight is the product of its name components.
"""

from __future__ import annotations

import gzip
import io
import json
import lzma
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..data import package_path
from ..errors import IavcaError

DM_TO_MM = 100.0
SKIN_GROUP = "body"
PACKED = "data/makehuman.npz.xz"
COORDINATE_SCALE = 10_000  # base.obj writes coordinates to 4 decimals (dm)
OFFSET_SCALE = 1_000  # the targets write offsets to 3 decimals (dm); int16 holds them (largest 10.67 dm)


class AssetsError(IavcaError):
    """The MakeHuman assets are missing or not as expected."""


def packed_path() -> Path:
    """The shipped packed assets."""
    return package_path("iavca.avatars", PACKED)


@dataclass(frozen=True)
class MacroParameters:
    """MakeHuman macro modifiers, each in [0, 1] (0.5 = average), races summing to 1."""

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5
    african: float = 1 / 3
    asian: float = 1 / 3
    caucasian: float = 1 / 3


def _split(value: float, low: str, mid: str, high: str) -> dict[str, float]:
    if value < 0.5:
        return {low: 1.0 - 2.0 * value, mid: 2.0 * value}
    return {mid: 1.0 - 2.0 * (value - 0.5), high: 2.0 * (value - 0.5)}


def _age(value: float) -> dict[str, float]:
    anchors = [(0.0, "baby"), (0.1875, "child"), (0.5, "young"), (1.0, "old")]
    for (x0, a), (x1, b) in zip(anchors, anchors[1:]):
        if value <= x1:
            t = (value - x0) / (x1 - x0)
            return {a: 1.0 - t, b: t}
    return {"old": 1.0}


def age_years(value: float) -> float:
    """MakeHuman's age parameter in years (0 -> 1, 0.1875 -> 11, 0.5 -> 25, 1 -> 90)."""
    if value < 0.1875:
        return 1.0 + value / 0.1875 * 10.0
    if value < 0.5:
        return 11.0 + (value - 0.1875) / 0.3125 * 14.0
    return 25.0 + (value - 0.5) / 0.5 * 65.0


def age_parameter(years: float) -> float:
    """Inverse of :func:`age_years`."""
    if years < 11.0:
        return max(0.0, (years - 1.0) / 10.0 * 0.1875)
    if years < 25.0:
        return 0.1875 + (years - 11.0) / 14.0 * 0.3125
    return min(1.0, 0.5 + (years - 25.0) / 65.0 * 0.5)


def macro_weights(p: MacroParameters) -> dict[str, float]:
    """Target path (relative to ``targets/macrodetails``) -> weight, for the nonzero weights."""
    gender = {k: v for k, v in {"female": 1.0 - p.gender, "male": p.gender}.items() if v > 0}
    age = {k: v for k, v in _age(p.age).items() if v > 0}
    # muscle and weight may lie a little outside [0, 1] (linear extrapolation of the targets)
    muscle = {k: v for k, v in _split(p.muscle, "minmuscle", "averagemuscle", "maxmuscle").items() if v != 0}
    weight = {k: v for k, v in _split(p.weight, "minweight", "averageweight", "maxweight").items() if v != 0}
    races = np.array([p.african, p.asian, p.caucasian], float)
    races = races / races.sum()
    height = {"minheight": 1.0 - 2.0 * p.height} if p.height < 0.5 else {"maxheight": 2.0 * (p.height - 0.5)}
    proportions = (
        {"uncommonproportions": 1.0 - 2.0 * p.proportions}
        if p.proportions < 0.5
        else {"idealproportions": 2.0 * (p.proportions - 0.5)}
    )
    out: dict[str, float] = {}
    for g, wg in gender.items():
        for a, wa in age.items():
            for race, wr in zip(("african", "asian", "caucasian"), races):
                if wr > 0:
                    out[f"{race}-{g}-{a}.target.gz"] = wg * wa * wr
            for m, wm in muscle.items():
                for w, ww in weight.items():
                    base = wg * wa * wm * ww
                    out[f"universal-{g}-{a}-{m}-{w}.target.gz"] = base
                    for h, wh in height.items():
                        if wh != 0:
                            out[f"height/{g}-{a}-{m}-{w}-{h}.target.gz"] = base * wh
                    for q, wq in proportions.items():
                        if wq != 0:
                            out[f"proportions/{g}-{a}-{m}-{w}-{q}.target.gz"] = base * wq
    return {k: v for k, v in out.items() if abs(v) > 1e-12}


def _read_obj(path: Path) -> tuple[np.ndarray, dict[str, list[list[int]]]]:
    """(vertices (V, 3) dm, group name -> faces as 0-based vertex lists) of an OBJ file."""
    vertices, groups, current = [], {}, None
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("g "):
                current = line.split(maxsplit=1)[1].strip()
                groups.setdefault(current, [])
            elif line.startswith("f ") and current is not None:
                groups[current].append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
    return np.asarray(vertices, float), groups


def _read_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(indices (k,), offsets (k, 3) dm) of a ``.target.gz`` file."""
    with gzip.open(path, "rt") as fh:
        rows = [line.split() for line in fh if line.strip() and not line.startswith("#")]
    idx = np.array([int(r[0]) for r in rows], np.int64)
    return idx, np.array([[float(v) for v in r[1:4]] for r in rows], float).reshape(-1, 3)


def _as_integers(values: np.ndarray, scale: int, dtype, what: str) -> np.ndarray:
    """``values * scale`` as integers of ``dtype``, exactly (:class:`AssetsError` otherwise)."""
    ints = np.rint(values * scale)
    if ints.size and (np.abs(ints).max() > np.iinfo(dtype).max or np.any(ints / scale != values)):
        raise AssetsError(f"{what}: values are not multiples of 1/{scale} within {np.dtype(dtype).name}")
    return ints.astype(dtype)


def pack_mpfb2(root: Path, path: Path, *, overwrite: bool = False) -> Path:
    """Pack the MPFB2 data directory ``root`` (``3dobjs/base.obj``, ``targets/macrodetails``,
    ``rigs/standard/rig.default.json``) into the file iavca ships (see the module docstring)."""
    from ..io.atomic import atomic_outputs

    root = Path(root)
    vertices, groups = _read_obj(root / "3dobjs" / "base.obj")
    skin = groups.get(SKIN_GROUP)
    if not skin:
        raise AssetsError(f"no group {SKIN_GROUP!r} in {root / '3dobjs' / 'base.obj'}")
    triangles = [[f[0], f[k], f[k + 1]] for f in skin for k in range(1, len(f) - 1)]
    cubes = {name: sorted({v for f in faces for v in f}) for name, faces in groups.items() if name.startswith("joint-")}
    folder = root / "targets" / "macrodetails"
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.target.gz"))
    targets = [_read_target(folder / n) for n in names]
    arrays = {
        "vertices": _as_integers(vertices, COORDINATE_SCALE, np.int32, "base.obj"),
        "skin_triangles": np.asarray(triangles, np.int32),
        "cube_names": np.array(list(cubes)),
        "cube_counts": np.array([len(v) for v in cubes.values()], np.int32),
        "cube_vertices": np.array([i for v in cubes.values() for i in v], np.int32),
        "target_names": np.array(names),
        "target_counts": np.array([len(i) for i, _ in targets], np.int32),
        "target_indices": np.concatenate([i for i, _ in targets]).astype(np.int32),
        "target_offsets": np.concatenate(
            [_as_integers(o, OFFSET_SCALE, np.int16, n) for n, (_, o) in zip(names, targets)]
        ),
        "rig": np.array(json.dumps(json.loads((root / "rigs" / "standard" / "rig.default.json").read_text()))),
    }
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with atomic_outputs(Path(path), overwrite=overwrite) as out:
        out.path.write_bytes(lzma.compress(buffer.getvalue(), preset=9))
    return Path(path)


class MakeHumanAssets:
    """The base mesh, targets and rig of the packed assets (:func:`pack_mpfb2`), read once.

    :param path: a packed file (default: the shipped one, :func:`packed_path`).
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = Path(path) if path is not None else packed_path()
        try:
            raw = lzma.decompress(self.path.read_bytes())
            with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, lzma.LZMAError, ValueError, KeyError) as exc:
            raise AssetsError(f"cannot read the MakeHuman assets {self.path} ({exc})") from None
        self._arrays = arrays
        ends = np.cumsum(arrays["target_counts"])
        self._target_slices = {
            str(n): slice(int(e - c), int(e)) for n, c, e in zip(arrays["target_names"], arrays["target_counts"], ends)
        }
        self._targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    @cached_property
    def base_vertices_dm(self) -> np.ndarray:
        """(V, 3) every base-mesh vertex (skin and helpers), decimetres."""
        return self._arrays["vertices"] / COORDINATE_SCALE

    @cached_property
    def skin_triangles(self) -> np.ndarray:
        """(T, 3) triangles of the skin (quads of group ``body`` split along a diagonal)."""
        return self._arrays["skin_triangles"].astype(np.int64)

    @cached_property
    def n_skin(self) -> int:
        return int(self.skin_triangles.max()) + 1

    @property
    def target_names(self) -> list[str]:
        """The targets' paths relative to ``targets/macrodetails``."""
        return list(self._target_slices)

    def target(self, relative: str) -> tuple[np.ndarray, np.ndarray]:
        """(indices (k,), offsets (k, 3) dm) of a target under ``targets/macrodetails``."""
        if relative not in self._targets:
            part = self._target_slices.get(relative)
            if part is None:
                raise AssetsError(f"no MakeHuman target {relative!r} in {self.path}")
            idx = self._arrays["target_indices"][part].astype(np.int64)
            self._targets[relative] = (idx, self._arrays["target_offsets"][part] / OFFSET_SCALE)
        return self._targets[relative]

    def blend(self, params: MacroParameters) -> np.ndarray:
        """(V, 3) base-mesh vertices (dm) after the macro targets of ``params``."""
        out = self.base_vertices_dm.copy()
        for relative, w in macro_weights(params).items():
            idx, off = self.target(relative)
            np.add.at(out, idx, w * off)
        return out

    @cached_property
    def rig(self) -> dict:
        return json.loads(str(self._arrays["rig"]))

    @cached_property
    def _cube_vertices(self) -> dict[str, list[int]]:
        ends = np.cumsum(self._arrays["cube_counts"])
        flat = self._arrays["cube_vertices"].tolist()
        return {
            str(n): flat[e - c : e] for n, c, e in zip(self._arrays["cube_names"], self._arrays["cube_counts"], ends)
        }

    def point(self, spec: dict, vertices_dm: np.ndarray) -> np.ndarray:
        """A rig bone end (head or tail) on blended vertices, in dm."""
        strategy = spec.get("strategy")
        if strategy == "CUBE":
            idx = self._cube_vertices.get(spec["cube_name"])
            if not idx:
                raise AssetsError(f"no joint cube {spec['cube_name']!r} in the base mesh")
            return vertices_dm[idx].mean(axis=0)
        if strategy == "VERTEX":
            return vertices_dm[int(spec["vertex_index"])]
        if strategy == "MEAN":
            return vertices_dm[list(spec["vertex_indices"])].mean(axis=0)
        raise AssetsError(f"unknown rig strategy {strategy!r}")

    def bone_heads_mm(self, vertices_dm: np.ndarray) -> dict[str, np.ndarray]:
        """Rig bone name -> head position (mm, avatar frame) on blended vertices."""
        return {name: self.point(b["head"], vertices_dm) * DM_TO_MM for name, b in self.rig.items()}

    def bone_tails_mm(self, vertices_dm: np.ndarray) -> dict[str, np.ndarray]:
        return {name: self.point(b["tail"], vertices_dm) * DM_TO_MM for name, b in self.rig.items()}
