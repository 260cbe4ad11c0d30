"""Body maps: which body of a user's OpenSim model drives which segment of the avatar.

A map (``skeletons/bodymaps/<name>.toml``, one per model family) has

* ``[segments]``: avatar segment -> user body; the segment turns with that body relative to the
  body's parent;
* ``[shared.<body>]``: one user body whose rotation relative to its parent is spread over a
  chain of avatar segments (the lumbar vertebrae and thorax under a single ``torso``), with
  per-axis shares (``extension`` about the parent's z axis, ``bending`` about x, ``rotation``
  about y; OpenSim's convention);
* ``[unmapped]``: user bodies the avatar has no segment for, each with what moves that part of
  the avatar instead (reported, e.g. the patella);
* ``detect``: bodies a model must have for the map to be chosen when none is named.

Avatar segments the map names nowhere keep their rest posture relative to their parent (e.g.
the head of an avatar driven by a model without a head joint).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..data import package_files, read_toml_file
from ..errors import InputError, UnknownNameError

#: The per-axis share keys of a ``[shared.<body>]`` table, with the axis of the parent's frame
#: each is about (OpenSim: x anterior, y up, z to the right).
SHARE_AXES = {"bending": 0, "rotation": 1, "extension": 2}


class BodyMapError(InputError):
    """A body map that does not fit the user's model or the avatar."""


@dataclass(frozen=True)
class SharedBody:
    """A user body whose rotation relative to its parent is spread over ``segments`` (parent
    first), ``shares`` (len(segments), 3): per segment the fraction about the parent's x, y
    and z axes (each column sums to 1)."""

    body: str
    segments: tuple[str, ...]
    shares: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class BodyMap:
    """One family's map (see the module docstring); ``source`` is the file it was read from."""

    name: str
    family: str
    segments: Mapping[str, str]
    shared: tuple[SharedBody, ...]
    unmapped: Mapping[str, str]
    detect: tuple[str, ...]
    source: Path

    @property
    def user_bodies(self) -> set[str]:
        """Every user body the map accounts for (driving, shared or unmapped)."""
        return set(self.segments.values()) | {s.body for s in self.shared} | set(self.unmapped)

    def driven_segments(self) -> set[str]:
        return set(self.segments) | {seg for s in self.shared for seg in s.segments}


def shipped_body_maps() -> dict[str, Path]:
    """Name -> path of the body maps shipped in ``skeletons/bodymaps``."""
    return package_files("iavca.skeletons", "bodymaps", ".toml")


def load_body_map(name_or_path: str | Path) -> BodyMap:
    """A shipped body map by name (``hamner``, ``gait2392``, ``rajagopal``, ``pose2sim``) or a
    TOML file of the same shape."""
    maps = shipped_body_maps()
    path = maps.get(str(name_or_path)) or Path(name_or_path)
    if not path.is_file():
        raise UnknownNameError("body map", str(name_or_path), maps)
    data = read_toml_file(path, "body map")
    known = {"name", "family", "detect", "segments", "shared", "unmapped"}
    if unknown := sorted(set(data) - known):
        raise BodyMapError("unknown key in body map", path=path, field=unknown[0], expected=", ".join(sorted(known)))
    segments = data.get("segments", {})
    if not isinstance(segments, dict) or not segments or not all(isinstance(v, str) for v in segments.values()):
        raise BodyMapError(
            "no avatar segments", path=path, field="[segments]", expected="avatar segment = user body name"
        )
    shared = []
    for body, spec in data.get("shared", {}).items():
        shared.append(_shared(path, body, spec))
    unmapped = data.get("unmapped", {})
    if not isinstance(unmapped, dict) or not all(isinstance(v, str) for v in unmapped.values()):
        raise BodyMapError("malformed table", path=path, field="[unmapped]", expected="user body = reason")
    detect = data.get("detect", [])
    if not isinstance(detect, list) or not all(isinstance(b, str) for b in detect):
        raise BodyMapError("malformed list", path=path, field="detect", expected="a list of body names")
    return BodyMap(
        str(data.get("name", path.stem)),
        str(data.get("family", "")),
        dict(segments),
        tuple(shared),
        dict(unmapped),
        tuple(detect),
        path,
    )


def _shared(path: Path, body: str, spec) -> SharedBody:
    field = f"[shared.{body}]"
    if isinstance(spec, dict) and (unknown := sorted(set(spec) - {"segments", *SHARE_AXES})):
        raise BodyMapError(
            "unknown key in body map",
            path=path,
            field=f"{field} {unknown[0]}",
            expected="segments, " + ", ".join(SHARE_AXES),
        )
    segs = spec.get("segments") if isinstance(spec, dict) else None
    if not isinstance(segs, list) or not segs or not all(isinstance(s, str) for s in segs):
        raise BodyMapError("no segments", path=path, field=f"{field} segments", expected="a list of avatar segments")
    columns = []
    for key in sorted(SHARE_AXES, key=SHARE_AXES.get):
        raw = spec.get(key, [1.0] * len(segs))
        ok = isinstance(raw, list) and len(raw) == len(segs) and all(isinstance(v, int | float) for v in raw)
        if not ok or min(raw) < 0 or sum(raw) <= 0:
            raise BodyMapError(
                "malformed shares",
                path=path,
                field=f"{field} {key}",
                expected=f"{len(segs)} numbers >= 0 with a positive sum",
                actual=repr(raw),
            )
        total = float(sum(raw))
        columns.append([float(v) / total for v in raw])
    return SharedBody(body, tuple(segs), tuple(zip(*columns, strict=True)))


def detect_body_map(bodies: Sequence[str]) -> BodyMap | None:
    """The shipped map that explains every body of a model (``bodies``, its body names) and
    whose ``detect`` bodies it has; the one naming most bodies when several do; None if none."""
    have = set(bodies)
    fits = []
    for path in sorted(shipped_body_maps().values()):
        m = load_body_map(path)
        if set(m.detect) <= have and have <= m.user_bodies:
            fits.append(m)
    return max(fits, key=lambda m: len(m.user_bodies & have), default=None)


def unexplained_bodies(bodies: Sequence[str]) -> tuple[list[str], BodyMap | None]:
    """(bodies of the model that the closest shipped map does not explain, that map), for an
    error message: closest is fewest unexplained bodies, then fewest bodies of the map the
    model lacks."""
    have = set(bodies)
    maps = [load_body_map(path) for path in sorted(shipped_body_maps().values())]
    if not maps:
        return sorted(have), None
    best = min(maps, key=lambda m: (len(have - m.user_bodies), len(m.user_bodies - have)))
    return sorted(have - best.user_bodies), best
