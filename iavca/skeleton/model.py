"""An OpenSim model ready for posing and fast forward kinematics.

:class:`Skeleton` loads a ``.osim`` once and answers :meth:`Skeleton.forward_kinematics` for
any set of coordinate values: coordinates are set with ``Coordinate.setValue(state, v,
False)`` and the state realized to position (no ``assemble()``, which clamps and moves bodies);
dependent coordinates of ``CoordinateCouplerConstraint``\\ s are computed from their coupler
functions, never taken from the input. :meth:`Skeleton.resolve` turns user values (degrees at
the edge) into model values (radians), enforcing ranges of motion and locks.

Frames: OpenSim ground, metres, Y up. The avatar frame conversion lives in
:mod:`iavca.skeleton.posemap`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data import package_path
from ..errors import IavcaError, InputError, UnknownNameError
from .bindings import opensim as osim

log = logging.getLogger(__name__)


#: How far (rad or m) a value may lie beyond a range before it counts as clamped: the public
#: models write their ranges rounded to 4 decimals (+-1.5708 for +-90 deg), and a motion at
#: its own model's bound must not be reported clamped by another model's exact bound.
RANGE_ROUNDING = 1e-4


class PoseError(IavcaError):
    """A pose that cannot be applied (out of range in strict mode, locked, unknown names)."""


def template_path() -> Path:
    """The shipped template skeleton ``iavca_template.osim``."""
    return package_path("iavca.skeletons", "iavca_template.osim")


@dataclass(frozen=True)
class CoordinateInfo:
    """A model coordinate. Values in SI (radians or metres)."""

    name: str
    joint: str
    rotational: bool
    range: tuple[float, float]
    default: float
    locked: bool
    dependent: bool  # driven by a coupler constraint

    def to_si(self, value: float) -> float:
        """Degrees -> radians for rotations (translations are already metres)."""
        return math.radians(value) if self.rotational else float(value)

    def from_si(self, value: float) -> float:
        return math.degrees(value) if self.rotational else float(value)


@dataclass(frozen=True)
class Clamped:
    """A coordinate value outside its range, and the value used (both in user units)."""

    name: str
    requested: float
    applied: float
    low: float
    high: float


@dataclass(frozen=True, eq=False)
class Resolved:
    """Model values for every coordinate (SI), after ranges, locks and couplers."""

    values: Mapping[str, float]
    clamped: tuple[Clamped, ...] = ()
    ignored: tuple[str, ...] = ()  # locked or dependent coordinates whose requested value was not used


@dataclass(frozen=True, eq=False)
class BodyPoses:
    """Forward kinematics in OpenSim ground (metres).

    ``rotations`` (B, 3, 3) and ``translations_m`` (B, 3) place each body frame; ``joint_centres_m``
    (J, 3) are the joint centres (origins of the joints' child frames).
    """

    bodies: tuple[str, ...]
    rotations: np.ndarray
    translations_m: np.ndarray
    joints: tuple[str, ...]
    joint_centres_m: np.ndarray

    def body(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        k = self.bodies.index(name)
        return self.rotations[k], self.translations_m[k]

    def joint_centre(self, name: str) -> np.ndarray:
        return self.joint_centres_m[self.joints.index(name)]


@dataclass
class _Coupler:
    dependent: str
    independents: tuple[str, ...]
    function: osim.Function = field(repr=False)


class Skeleton:
    """An OpenSim model loaded for repeated forward kinematics.

    :param path: a ``.osim`` file (default: the shipped template).
    """

    def __init__(self, path: str | Path | None = None, *, check: bool = True) -> None:
        """Load ``path`` (default: the iavca template). A file other than the template is a
        user's and is checked first (:func:`iavca.skeleton.checks.check_user_model`: its XML,
        then a load in a child process, so that a file that crashes OpenSim gives an
        :class:`InputError`); ``check=False`` for a file iavca wrote itself."""
        self.path = Path(path) if path is not None else template_path()
        if not self.path.is_file():
            raise InputError("no such OpenSim model file", path=self.path)
        if check and path is not None and self.path.resolve() != template_path().resolve():
            from .checks import check_user_model

            check_user_model(self.path)
        try:
            self.model = osim.Model(str(self.path))
            self.state = self.model.initSystem()
        except RuntimeError as exc:
            raise InputError(
                f"OpenSim cannot load the model ({str(exc).strip().splitlines()[0]})", path=self.path
            ) from None
        self.name = self.model.getName()
        cs = self.model.getCoordinateSet()
        self._coords = [cs.get(i) for i in range(cs.getSize())]
        self._couplers = self._read_couplers()
        dependents = {c.dependent for c in self._couplers}
        self.coordinates: dict[str, CoordinateInfo] = {}
        for c in self._coords:
            rotational = _is_rotational(c)
            self.coordinates[c.getName()] = CoordinateInfo(
                c.getName(),
                c.getJoint().getName(),
                rotational,
                (c.getRangeMin(), c.getRangeMax()),
                c.getDefaultValue(),
                bool(c.getDefaultLocked()),
                c.getName() in dependents,
            )
        bs = self.model.getBodySet()
        self._bodies = [bs.get(i) for i in range(bs.getSize())]
        js = self.model.getJointSet()
        self._joints = [js.get(i) for i in range(js.getSize())]
        self.bodies = tuple(b.getName() for b in self._bodies)
        self.joints = tuple(j.getName() for j in self._joints)
        self._joint_frames = [j.getChildFrame() for j in self._joints]
        self.joint_parent = {j.getName(): _body_of(j.getParentFrame()) for j in self._joints}
        self.joint_child = {j.getName(): _body_of(j.getChildFrame()) for j in self._joints}

    def _read_couplers(self) -> list[_Coupler]:
        out = []
        cset = self.model.getConstraintSet()
        for i in range(cset.getSize()):
            c = osim.CoordinateCouplerConstraint.safeDownCast(cset.get(i))
            if c is None or not c.isEnforced(self.state):
                continue
            names = c.getIndependentCoordinateNames()
            out.append(
                _Coupler(
                    c.getDependentCoordinateName(), tuple(names.get(k) for k in range(names.getSize())), c.getFunction()
                )
            )
        return out

    # ------------------------------------------------------------------ names
    @property
    def independent_coordinates(self) -> list[str]:
        return [n for n, c in self.coordinates.items() if not c.dependent]

    def info(self, name: str) -> CoordinateInfo:
        try:
            return self.coordinates[name]
        except KeyError:
            raise UnknownNameError(f"coordinate of {self.name}", name, self.coordinates) from None

    # ------------------------------------------------------------------ posing
    def resolve(
        self, values: Mapping[str, float], *, degrees: bool = True, strict: bool = False, warn: bool = True
    ) -> Resolved:
        """Model values (SI) for a pose given by coordinate name.

        :param values: coordinate name -> value, in degrees (or SI if ``degrees`` is false) for
            rotations and metres for translations. Unnamed coordinates take their defaults.
        :param strict: raise :class:`PoseError` for out-of-range values instead of clamping.
        :param warn: log clamped and ignored coordinates as warnings.
        :returns: every coordinate's value, with the clamped and ignored ones listed; clamping
            and ignoring are logged as warnings.
        """
        out = {n: c.default for n, c in self.coordinates.items()}
        clamped, ignored = [], []
        for name, raw in values.items():
            info = self.info(name)
            if not np.isfinite(raw):
                raise PoseError(f"coordinate {name}: value must be finite, got {raw}")
            if info.dependent:
                ignored.append(name)
                continue
            value = info.to_si(raw) if degrees else float(raw)
            if info.locked:
                if abs(value - info.default) > 1e-12:
                    if strict:
                        raise PoseError(
                            f"coordinate {name} is locked at {info.from_si(info.default):g}; cannot set {raw:g}"
                        )
                    ignored.append(name)
                continue
            low, high = info.range
            if value < low - RANGE_ROUNDING or value > high + RANGE_ROUNDING:
                conv = info.from_si if degrees else float
                c = Clamped(name, float(raw), conv(min(max(value, low), high)), conv(low), conv(high))
                if strict:
                    raise PoseError(f"coordinate {name} = {raw:g} is outside its range [{c.low:g}, {c.high:g}]")
                clamped.append(c)
                value = min(max(value, low), high)
            out[name] = value  # within the rounding of a bound: kept as given
        self._apply_couplers(out)
        if clamped and warn:
            log.warning(
                "clamped to the range of motion: %s",
                ", ".join(f"{c.name} {c.requested:g} -> {c.applied:g}" for c in clamped),
            )
        if ignored and warn:
            log.warning("ignored (locked or set by a coupler): %s", ", ".join(ignored))
        return Resolved(out, tuple(clamped), tuple(ignored))

    def _apply_couplers(self, values: dict[str, float]) -> None:
        for c in self._couplers:
            x = osim.Vector(len(c.independents), 0.0)
            for k, name in enumerate(c.independents):
                x.set(k, values[name])
            values[c.dependent] = c.function.calcValue(x)

    def forward_kinematics(self, values_si: Mapping[str, float]) -> BodyPoses:
        """Place every body and joint centre for model values (SI, every coordinate given,
        e.g. from :meth:`resolve`). Costs well under a millisecond for the template."""
        state = self.state
        for c in self._coords:
            if not c.getDefaultLocked():
                c.setValue(state, values_si[c.getName()], False)
        self.model.realizePosition(state)
        rot = np.empty((len(self._bodies), 3, 3))
        trans = np.empty((len(self._bodies), 3))
        for k, body in enumerate(self._bodies):
            t = body.getTransformInGround(state)
            r = t.R()
            rot[k] = [[r.get(i, j) for j in range(3)] for i in range(3)]
            trans[k] = t.p().to_numpy()
        centres = np.array([f.getPositionInGround(state).to_numpy() for f in self._joint_frames])
        return BodyPoses(self.bodies, rot, trans, self.joints, centres)

    def pose(
        self, values: Mapping[str, float], *, degrees: bool = True, strict: bool = False
    ) -> tuple[Resolved, BodyPoses]:
        """:meth:`resolve` then :meth:`forward_kinematics`."""
        resolved = self.resolve(values, degrees=degrees, strict=strict)
        return resolved, self.forward_kinematics(resolved.values)


def _is_rotational(coord: osim.Coordinate) -> bool:
    """Whether a coordinate is an angle. OpenSim calls a coordinate that drives an axis through
    a non-identity function (the lumbar shares) "Coupled"; it is an angle when it drives one of
    the joint's rotation axes."""
    kind = coord.getMotionType()
    if kind != osim.Coordinate.Coupled:
        return kind == osim.Coordinate.Rotational
    joint = osim.CustomJoint.safeDownCast(coord.getJoint())
    if joint is None:
        return True
    st = joint.getSpatialTransform()
    for k in range(3):
        names = st.getTransformAxis(k).getCoordinateNamesInArray()
        if any(names.get(i) == coord.getName() for i in range(names.getSize())):
            return True
    return False


def _body_of(frame: osim.Frame) -> str:
    """The name of the body (or ground) a joint frame is attached to."""
    base = frame.findBaseFrame()
    return base.getName()


def resolve_motion(skeleton: Skeleton, motion, *, strict: bool = False) -> list[Resolved]:
    """Model values of every frame of ``motion`` (a :class:`~iavca.skeleton.motion.Motion`).

    Columns that are dependent coordinates are recomputed from their couplers (files store
    them inconsistently); coordinates missing from the file keep their defaults (one warning);
    a file most of whose columns are not coordinates of the model is refused (it was written
    for another model family: apply a coordinate map).
    """
    known = [c for c in motion.columns if c in skeleton.coordinates]
    unknown = [c for c in motion.columns if c not in skeleton.coordinates]
    if not known or len(unknown) > len(known):
        raise InputError(
            f"motion for another model: {len(unknown)} of {len(motion.columns)} columns are not coordinates of "
            f"{skeleton.name} (e.g. {', '.join(unknown[:4])}); pass a coordinate map (--map)",
            path=motion.source or None,
        )
    if unknown:
        log.warning(
            "%s: ignoring columns that are not coordinates of %s: %s", motion.source, skeleton.name, ", ".join(unknown)
        )
    missing = [n for n in skeleton.independent_coordinates if n not in motion.columns]
    if missing:
        log.warning(
            "%s: %d coordinates are not in the file and keep their defaults: %s",
            motion.source,
            len(missing),
            ", ".join(missing),
        )
    columns = [motion.columns.index(c) for c in known if not skeleton.coordinates[c].dependent]
    frames = []
    for k in range(motion.n_frames):
        row = {motion.columns[c]: float(motion.values[k, c]) for c in columns}
        frames.append(skeleton.resolve(row, degrees=motion.in_degrees, strict=strict, warn=False))  # one summary below
    summary = clamping(frames)
    if summary:
        log.warning(
            "%s: clamped to the range of motion in some frames: %s",
            motion.source,
            ", ".join(f"{n} ({c.frames} frames, up to {c.largest_excess:g} beyond)" for n, c in summary.items()),
        )
    return frames


@dataclass(frozen=True)
class ClampedCoordinate:
    """How a coordinate was clamped over a motion's frames: in how many, and by how much at most
    (in the values' units: degrees for rotations given in degrees, else radians or metres)."""

    frames: int
    largest_excess: float


def clamping(frames: Sequence[Resolved]) -> dict[str, ClampedCoordinate]:
    """Coordinate name -> :class:`ClampedCoordinate`, for the coordinates clamped in any of
    ``frames`` (:meth:`Skeleton.resolve` results)."""
    counts: dict[str, int] = {}
    excess: dict[str, float] = {}
    for r in frames:
        for c in r.clamped:
            counts[c.name] = counts.get(c.name, 0) + 1
            excess[c.name] = max(excess.get(c.name, 0.0), abs(c.requested - c.applied))
    return {n: ClampedCoordinate(counts[n], excess[n]) for n in counts}
