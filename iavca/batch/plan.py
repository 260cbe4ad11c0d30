"""A batch plan (TOML) read and checked: avatars x poses and motions x deformers, one
:class:`Case` each.

A plan is untrusted input. Every key is checked against the schema below, with an
:class:`~iavca.errors.InputError` naming the key path (``avatars[1].spec.mass_kg``), what it should
hold and what it holds; names that become directory names (an avatar's ``name``, the poses,
the deformers, a motion file's stem) must be plain names (:data:`SAFE_NAME`), so no case
directory can lie outside ``OUTDIR/cases``; poses and deformers must exist; every path is
resolved against the plan's own directory.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

#: What a name that becomes part of a directory name may be: a letter or digit, then letters,
#: digits, ``_ . + -`` (no path separator, no ``..``), at most 64 characters.
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")
TOP_KEYS = {"resolution", "deformers", "poses", "motions", "outputs", "avatars"}
AVATAR_KEYS = {"name", "preset", "spec", "file"}
MOTION_KEYS = {"file", "map", "stride", "osim", "fast"}
OUTPUT_KEYS = {"vtu", "png"}

EXAMPLE_PLAN = """\
# iavca batch plan: every avatar x every pose and motion x every deformer is one case.
resolution = "small"            # small or standard (embedded avatars)
deformers = ["dqs"]             # any registered deformer (iavca plugins)
poses = ["sitting", "squatting"]  # named poses: standing, walking, running, sitting, squatting

# motions = [{ file = "walk.mot", map = "rajagopal", stride = 2 }]   # paths relative to this file
# motions = [{ file = "squat.mot", osim = "LaiUhlrich2022_scaled.osim" }]  # driven by its own model
# motions = [{ file = "walk.mot", fast = true }]   # skinning and repair only, as iavca repose --fast

[outputs]
vtu = true                      # the repositioned model of each pose (motions: XDMF series)
png = false                     # a picture of each pose

[[avatars]]
preset = "female_small"

[[avatars]]
name = "tall_man"
spec = { sex = "male", height_m = 1.90, mass_kg = 85.0 }

# [[avatars]]
# file = "body.k"                 # a labelled model with joint-centre node sets or bones
"""


@dataclass(frozen=True)
class Case:
    """One case: avatar, deformer and one pose or motion; ``key`` names its directory."""

    avatar: dict
    deformer: str
    pose: str | None
    motion: dict | None
    resolution: str
    outputs: dict

    @property
    def avatar_name(self) -> str:
        a = self.avatar
        return a.get("name") or a.get("preset") or Path(a.get("file", "avatar")).stem

    @property
    def what(self) -> str:
        return self.pose if self.pose else Path(self.motion["file"]).stem

    @property
    def key(self) -> str:
        """The case's directory name: ``avatar__deformer__pose`` (``+`` in a deformer's name as ``-``)."""
        return f"{self.avatar_name}__{self.deformer.replace('+', '-')}__{self.what}"

    def inputs(self) -> dict:
        out = {
            "avatar": self.avatar,
            "deformer": self.deformer,
            "pose": self.pose,
            "motion": self.motion,
            "resolution": self.resolution,
            "outputs": self.outputs,
        }
        if self.motion:
            out["motion_sha256"] = file_hash(Path(self.motion["file"]))
            if "osim" in self.motion:
                out["osim_sha256"] = file_hash(Path(self.motion["osim"]))
        if "file" in self.avatar:
            out["avatar_sha256"] = file_hash(Path(self.avatar["file"]))
        return out

    def content_hash(self) -> str:
        text = json.dumps({"inputs": self.inputs(), "iavca": importlib.metadata.version("iavca")}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def file_hash(path: Path) -> str:
    """The first 20 hex digits of a file's SHA-256."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:20]
    except OSError as exc:
        raise InputError(f"cannot read a file the plan names ({exc.strerror or exc})", path=path) from None


class _Checker:
    """Type checks that name the plan file and the key path."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, message: str, key: str, expected: str, actual: object) -> InputError:
        shown = repr(actual) if not isinstance(actual, str) else actual
        return InputError(message, path=self.path, field=key, expected=expected, actual=shown[:120])

    def table(self, value: object, key: str, allowed: set[str]) -> dict:
        if not isinstance(value, dict):
            raise self.fail("not a table", key, "a TOML table", f"{type(value).__name__} {value!r}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                "unknown key", f"{key}.{unknown[0]}" if key else unknown[0], " | ".join(sorted(allowed)), unknown[0]
            )
        return value

    def array(self, value: object, key: str) -> list:
        if not isinstance(value, list):
            raise self.fail("not an array", key, "a TOML array [...]", f"{type(value).__name__} {value!r}")
        return value

    def string(self, value: object, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail("not a string", key, "a string", f"{type(value).__name__} {value!r}")
        return value

    def name(self, value: object, key: str) -> str:
        text = self.string(value, key)
        if not SAFE_NAME.fullmatch(text) or ".." in text:
            raise self.fail(
                "not a plain name (it names a directory)", key, "letters, digits and _ . + - (no / or ..)", text
            )
        return text

    def number(self, value: object, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail("not a number", key, "a number", f"{type(value).__name__} {value!r}")
        return float(value)

    def boolean(self, value: object, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail("not a boolean", key, "true or false", f"{type(value).__name__} {value!r}")
        return value

    def file(self, value: object, key: str) -> str:
        """An existing file's absolute path, relative paths taken from the plan's directory."""
        text = self.string(value, key)
        if not text or "\x00" in text:
            raise self.fail("not a file path", key, "a path", text)
        resolved = (self.path.parent / text).resolve() if not Path(text).is_absolute() else Path(text)
        if not resolved.is_file():
            raise self.fail("no such file", key, f"a file (relative paths from {self.path.parent})", str(resolved))
        return str(resolved)


def read_plan(path: str | Path) -> list[Case]:
    """The cases of a plan file, in order (avatar, deformer, then poses, then motions).

    :raises InputError: anything the schema does not allow, naming the key path.
    """
    from ..avatars.bodies import BodySpec, presets
    from ..avatars.resolutions import resolutions
    from ..data import read_toml_file
    from ..plugins import deformers as registered_deformers
    from ..repositioning.pipeline import DEFAULT_DEFORMER
    from ..skeleton.bodymap import shipped_body_maps
    from ..skeleton.motion import shipped_maps
    from ..skeleton.poses import named_poses

    path = Path(path)
    check = _Checker(path)
    plan = check.table(read_toml_file(path, "plan"), "", TOP_KEYS)
    resolution = check.string(plan.get("resolution", "small"), "resolution")
    if resolution not in resolutions():
        raise check.fail("unknown resolution", "resolution", " | ".join(resolutions()), resolution)
    known_deformers = registered_deformers().names()
    deformers = [
        check.name(d, f"deformers[{k}]")
        for k, d in enumerate(check.array(plan.get("deformers", [DEFAULT_DEFORMER]), "deformers"))
    ]
    for k, d in enumerate(deformers):
        if d not in known_deformers:
            raise check.fail("unknown deformer", f"deformers[{k}]", " | ".join(known_deformers), d)
    poses = [check.name(p, f"poses[{k}]") for k, p in enumerate(check.array(plan.get("poses", []), "poses"))]
    for k, p in enumerate(poses):
        if p not in named_poses():
            raise check.fail("unknown pose", f"poses[{k}]", " | ".join(sorted(named_poses())), p)
    motions = []
    for k, m in enumerate(check.array(plan.get("motions", []), "motions")):
        m = check.table(m, f"motions[{k}]", MOTION_KEYS)
        if "file" not in m:
            raise check.fail("a motion needs a file", f"motions[{k}].file", "a .mot path", "none")
        motion = {"file": check.file(m["file"], f"motions[{k}].file")}
        check.name(Path(motion["file"]).stem, f"motions[{k}].file (its name)")
        if "osim" in m:  # the user's own model drives the avatar; "map" then names its body map
            motion["osim"] = check.file(m["osim"], f"motions[{k}].osim")
        if "map" in m:
            name = check.string(m["map"], f"motions[{k}].map")  # a shipped map, else a map file
            shipped = shipped_body_maps() if "osim" in motion else shipped_maps()
            motion["map"] = name if name in shipped else check.file(name, f"motions[{k}].map")
        if "stride" in m:
            stride = m["stride"]
            if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
                raise check.fail("not a stride", f"motions[{k}].stride", "a whole number >= 1", stride)
            motion["stride"] = stride
        if "fast" in m:
            motion["fast"] = check.boolean(m["fast"], f"motions[{k}].fast")
        motions.append(motion)
    if not poses and not motions:
        raise check.fail("the plan has no poses and no motions", "poses", "at least one pose or motion", "none")
    outputs = check.table(plan.get("outputs", {}), "outputs", OUTPUT_KEYS)
    outputs = {"vtu": True, "png": False, **{k: check.boolean(v, f"outputs.{k}") for k, v in outputs.items()}}
    avatars_in = check.array(plan.get("avatars"), "avatars") if "avatars" in plan else []
    if not avatars_in:
        raise check.fail("the plan lists no avatars", "avatars", "[[avatars]] tables", "none")
    avatars = [_avatar(check, a, f"avatars[{k}]", presets(), BodySpec) for k, a in enumerate(avatars_in)]
    cases = [Case(a, d, p, None, resolution, outputs) for a in avatars for d in deformers for p in poses]
    cases += [Case(a, d, None, m, resolution, outputs) for a in avatars for d in deformers for m in motions]
    keys = [c.key for c in cases]
    if len(set(keys)) != len(keys):
        raise check.fail(
            "two cases would share a directory (same avatar name, deformer and pose)",
            "avatars",
            "unique names",
            ", ".join(sorted({k for k in keys if keys.count(k) > 1})),
        )
    return cases


def _avatar(check: _Checker, value: object, key: str, known_presets: dict, body_spec: type) -> dict:
    """One ``[[avatars]]`` table, checked: exactly one of preset, spec, file, and a plain name."""
    a = check.table(value, key, AVATAR_KEYS)
    given = [x for x in ("preset", "spec", "file") if x in a]
    if len(given) != 1:
        raise check.fail(
            "each avatar needs exactly one of preset, spec, file",
            key,
            "preset | spec | file",
            ", ".join(given) or "none",
        )
    out: dict = {}
    if "name" in a:
        out["name"] = check.name(a["name"], f"{key}.name")
    if "preset" in a:
        out["preset"] = check.string(a["preset"], f"{key}.preset")
        if out["preset"] not in known_presets:
            raise check.fail("unknown preset", f"{key}.preset", " | ".join(sorted(known_presets)), out["preset"])
    elif "spec" in a:
        fields = {f.name for f in dataclasses.fields(body_spec)}
        spec = check.table(a["spec"], f"{key}.spec", fields)
        checked = {}
        for name, v in spec.items():
            if name == "sex":
                if isinstance(v, str):
                    checked[name] = v
                else:
                    checked[name] = check.number(v, f"{key}.spec.sex")
            else:
                checked[name] = check.number(v, f"{key}.spec.{name}")
        try:
            body_spec(**checked)
        except InputError as exc:
            raise check.fail(exc.reason, f"{key}.spec.{exc.field}", exc.expected or "", exc.actual or "") from None
        out["spec"] = checked
        if "name" not in out:
            raise check.fail("an avatar given by spec needs a name", f"{key}.name", "a name", "none")
    else:
        out["file"] = check.file(a["file"], f"{key}.file")
    if "name" not in out:
        check.name(out.get("preset") or Path(out["file"]).stem, f"{key} (its name: give name = ...)")
    return out
