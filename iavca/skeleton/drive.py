"""What moves the avatar's segments: the template's forward kinematics, or a user's own model.

A *driver* turns one set of coordinate values (SI) into :class:`DrivenPose`: the segment
transforms the deformer takes, and, for a user's model, what that model says each of its
bodies did (to measure how closely the avatar follows, :mod:`iavca.repositioning.fidelity`).

:class:`TemplateDriver` is the template scaled to the avatar: its forward kinematics through
the pose mapper (:mod:`iavca.skeleton.posemap`).

:class:`UserDriver` is a user's OpenSim model of a known family (:mod:`iavca.skeleton.bodymap`):

1. **Registration** (:meth:`UserDriver.fit`): the user's coordinates at which its segments
   point as the avatar's do at rest (a bounded least-squares fit of the primary axes, each
   from a body's joint centre to its child's, with a small pull towards the model's
   defaults that settles the twists), and the scale and offset that best overlay the user's
   joint centres on the avatar's there (the frames' rotation fixed).
2. **Driving** (:meth:`UserDriver.drive`): each avatar segment turns relative to its parent
   exactly as its user body turns relative to the user parent, as a change from the
   registered pose (``G = A R_p0 R_p^T R_b R_b0^T A^T``, ``A`` the OpenSim-to-avatar
   rotation); a shared body's change is split over its chain per axis, the last segment
   taking the remainder so that the chain's end turns exactly as the body. Positions follow
   the avatar's own bones: each segment hangs from its parent at the avatar's joint centre,
   displaced by the change of the user's joint centre in the parent's frame (the knee's
   glide), scaled; the pelvis moves as the user's, scaled.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..data import package_toml
from .bodymap import BodyMap, BodyMapError
from .posemap import PoseMapper
from .transforms import SegmentTransforms

log = logging.getLogger(__name__)

#: Weight (per radian) pulling each coordinate towards the model's default in the registration:
#: small against the axes' misfit (a unit vector's change per radian is 1), enough to settle
#: the twists (hip and arm rotation, pronation) that the axes do not see.
REGISTRATION_PULL = 0.02


@dataclass(frozen=True, eq=False)
class DrivenPose:
    """One frame as a driver made it.

    ``transforms``: the avatar's segment transforms. For a user's model also, per compared
    pair (:attr:`UserDriver.pairs`), ``expected`` (P, 3, 3): the rotation the user's model
    says the pair's child made relative to its parent (a change from the registered pose, in
    the avatar frame; for the pelvis, relative to ground), and ``user_centres_mm`` (P, 3): the
    user's joint centre of each pair's child, registered onto the avatar (scale and offset).
    """

    transforms: SegmentTransforms
    expected: np.ndarray | None = None
    user_centres_mm: np.ndarray | None = None


@dataclass(frozen=True)
class Pair:
    """An avatar segment ``child`` compared with the user body it follows: the segment's
    rotation relative to ``parent`` (the nearest segment up the tree that follows a user body,
    ``parent_body``; None and "ground" for the root) against ``body``'s relative to
    ``parent_body``; ``at``: the avatar segment whose own joint is ``body``'s joint (``child``,
    or the first of a shared chain)."""

    body: str
    child: str
    parent: str | None
    parent_body: str
    at: str


class TemplateDriver:
    """The template scaled to the avatar: forward kinematics, then the pose mapper."""

    def __init__(self, skeleton, mapper: PoseMapper) -> None:
        self.skeleton = skeleton
        self.template = skeleton  # what a user's model would be registered to
        self.mapper = mapper
        self.pairs: tuple[Pair, ...] = ()

    def drive(self, values_si: Mapping[str, float]) -> DrivenPose:
        return DrivenPose(self.mapper.map(self.skeleton.forward_kinematics(values_si)).transforms)


@dataclass(frozen=True, eq=False)
class Registration:
    """How a user's model was laid onto the avatar.

    ``reference_si``: its coordinates (SI) at the avatar's rest posture; ``axis_error_deg``:
    per avatar segment fitted, the angle left between its primary axis and the user body's;
    ``scale`` (avatar length / user length) and ``offset_mm`` (3,) of
    ``x_avatar = scale * 1000 A x_user + offset``; ``centre_distance_mm``: per compared pair,
    how far the user's joint centre lies from the avatar's after that.
    """

    reference_si: Mapping[str, float]
    axis_error_deg: Mapping[str, float]
    scale: float
    offset_mm: np.ndarray
    centre_distance_mm: Mapping[str, float]


class UserDriver:
    """A user's OpenSim model driving the avatar's segments (see the module docstring).

    Use :meth:`fit`; attributes: ``skeleton`` (the user's :class:`~iavca.skeleton.model.Skeleton`),
    ``template`` (the scaled template it is registered to), ``body_map``, ``registration``,
    ``pairs`` (what :meth:`drive` reports on), ``rest_centres_mm`` (avatar segment -> its own
    joint centre at rest, mm) and ``held`` (avatar segments no user body drives: they keep their
    rest posture relative to their parent).
    """

    def __init__(self, skeleton, body_map: BodyMap, mapper: PoseMapper, template, compared=None) -> None:
        self.skeleton = skeleton
        self.template = template
        self.body_map = body_map
        self.segments = mapper.segments
        self._rot = mapper.frame.rotation
        self._to_mm = mapper.frame.scale
        self._centres_mm = np.asarray(mapper.rest_proximal_mm)
        self.rest_centres_mm = dict(zip(self.segments, self._centres_mm, strict=True))
        self._index = {s: i for i, s in enumerate(self.segments)}
        self._parent_joint = {child: j for j, child in template.joint_child.items()}
        parents = {s: template.joint_parent[self._parent_joint[s]] for s in self.segments}
        self._avatar_parent = {s: (None if p == "ground" else p) for s, p in parents.items()}
        user_parent = {child: skeleton.joint_parent[j] for j, child in skeleton.joint_child.items()}
        self._user_joint = {child: j for j, child in skeleton.joint_child.items()}  # body -> its parent joint
        self._joint_index = {j: k for k, j in enumerate(skeleton.joints)}
        self._user_parent = user_parent
        self._check(body_map, user_parent)
        self._order = _parents_first(self.segments, self._avatar_parent)
        self._chain_of = {seg: (s, i) for s in body_map.shared for i, seg in enumerate(s.segments)}
        self.pairs = self._pairs(set(compared) if compared is not None else set(self.segments))
        self.held = tuple(s for s in self.segments if s not in body_map.driven_segments())
        self.registration: Registration | None = None
        self._ref = None

    @classmethod
    def fit(cls, skeleton, body_map: BodyMap, mapper: PoseMapper, template, compared=None) -> UserDriver:
        """Check ``body_map`` against the user's ``skeleton`` and the avatar (``mapper``: the
        template's pose mapper at the avatar's rest pose; ``template``: the scaled template
        :class:`~iavca.skeleton.model.Skeleton`, for the segments' tree), then register the
        model to the avatar. ``compared``: the segments to report on (those of the mesh that
        move rigidly; default all)."""
        driver = cls(skeleton, body_map, mapper, template, compared)
        driver._register(mapper)
        return driver

    # ---------------------------------------------------------------- checks
    def driver_of(self, segment: str | None) -> str | None:
        """The user body whose motion ``segment`` ends up following (None: ground or held)."""
        if segment is None:
            return "ground"
        if segment in self.body_map.segments:
            return self.body_map.segments[segment]
        for s in self.body_map.shared:
            if segment == s.segments[-1]:
                return s.body
        return None

    def _check(self, body_map: BodyMap, user_parent: Mapping[str, str]) -> None:
        path, bodies = body_map.source, set(self.skeleton.bodies)
        unknown_seg = sorted(body_map.driven_segments() - set(self.segments))
        if unknown_seg:
            raise BodyMapError(
                "the map names segments the avatar does not have",
                path=path,
                field=unknown_seg[0],
                expected=", ".join(self.segments),
            )
        missing = sorted((set(body_map.segments.values()) | {s.body for s in body_map.shared}) - bodies)
        if missing:
            raise BodyMapError(
                f"the map names bodies {self.skeleton.path.name} does not have: {', '.join(missing)}",
                path=path,
                expected=", ".join(self.skeleton.bodies),
            )
        unexplained = sorted(bodies - body_map.user_bodies)
        if unexplained:
            raise BodyMapError(
                f"bodies of {self.skeleton.path.name} the map does not say what to do with: {', '.join(unexplained)} "
                "(drive a segment with each under [segments] or [shared], or list it under [unmapped])",
                path=path,
            )
        for seg, body in body_map.segments.items():
            parent = self._avatar_parent.get(seg)
            if self.driver_of(parent) != user_parent[body]:
                raise BodyMapError(
                    f"segment {seg} follows {body}, whose parent is {user_parent[body]}, but the avatar's parent "
                    f"segment {parent} follows {self.driver_of(parent)}",
                    path=path,
                    field=seg,
                )
        for s in body_map.shared:
            for prev, seg in zip(s.segments, s.segments[1:], strict=False):
                if self._avatar_parent.get(seg) != prev:
                    raise BodyMapError(
                        f"[shared.{s.body}]: {seg}'s parent segment is {self._avatar_parent.get(seg)}, not {prev}",
                        path=path,
                    )
            first_parent = self._avatar_parent.get(s.segments[0])
            if self.driver_of(first_parent) != user_parent[s.body]:
                raise BodyMapError(
                    f"[shared.{s.body}]: {s.segments[0]}'s parent segment {first_parent} does not follow "
                    f"{user_parent[s.body]}, the parent of {s.body}",
                    path=path,
                )

    def _pairs(self, compared: set[str]) -> tuple[Pair, ...]:
        """Every compared segment that follows a user body, against the nearest compared one up
        the tree that does too."""
        out = []
        for seg in self._order:
            body = self.driver_of(seg)
            if seg not in compared or body is None:
                continue
            parent = self._avatar_parent[seg]
            while parent is not None and (parent not in compared or self.driver_of(parent) is None):
                parent = self._avatar_parent[parent]
            chain = self._chain_of.get(seg)
            at = chain[0].segments[0] if chain is not None else seg
            out.append(Pair(body, seg, parent, self.driver_of(parent), at))
        return tuple(out)

    # ---------------------------------------------------------------- registration
    def _axis_targets(self, mapper: PoseMapper) -> list[tuple[str, str, str, np.ndarray]]:
        """(avatar segment, user proximal body, user distal body, avatar rest axis (3,)) for every
        segment followed one-to-one whose primary axis ends at a joint of a followed child."""
        axes = package_toml("iavca.skeletons", "segments.toml")
        child_of_joint = {}
        for seg in self.segments:
            spec = axes.get(seg, {})
            if "distal" in spec:
                child_of_joint[seg] = spec["distal"]
        out = []
        for k, seg in enumerate(self.segments):
            if seg not in self.body_map.segments or seg not in child_of_joint:
                continue
            distal_child = next((c for c in self.segments if self._parent_joint[c] == child_of_joint[seg]), None)
            user_child = self._first_driver(distal_child)
            if user_child is None:
                continue
            a = mapper.rest_distal_mm[k] - mapper.rest_proximal_mm[k]
            out.append((seg, self.body_map.segments[seg], user_child, a / np.linalg.norm(a)))
        return out

    def _first_driver(self, segment: str | None) -> str | None:
        """The user body at whose joint ``segment``'s own joint sits (one-to-one or a chain's start)."""
        if segment is None:
            return None
        if segment in self.body_map.segments:
            return self.body_map.segments[segment]
        chain = self._chain_of.get(segment)
        return chain[0].body if chain is not None and chain[1] == 0 else None

    def _register(self, mapper: PoseMapper) -> None:
        sk = self.skeleton
        targets = self._axis_targets(mapper)
        free = [n for n, c in sk.coordinates.items() if c.rotational and not c.locked and not c.dependent]
        default = {n: c.default for n, c in sk.coordinates.items()}
        low = np.array([sk.coordinates[n].range[0] for n in free])
        high = np.array([sk.coordinates[n].range[1] for n in free])
        x0 = np.clip([default[n] for n in free], low, high)

        def values(x):
            v = dict(default)
            v.update(zip(free, x, strict=True))
            return sk.resolve(v, degrees=False, warn=False).values

        def residuals(x):
            poses = sk.forward_kinematics(values(x))
            res = [self._axis(poses, prox, dist) - axis for _, prox, dist, axis in targets]
            res.append(REGISTRATION_PULL * (x - x0))
            return np.concatenate(res)

        fit = least_squares(residuals, x0, bounds=(low - 1e-12, high + 1e-12), method="trf", xtol=1e-12, ftol=1e-12)
        reference = dict(values(fit.x))
        poses = sk.forward_kinematics(reference)
        errors = {
            seg: float(np.degrees(np.arccos(np.clip(self._axis(poses, prox, dist) @ axis, -1.0, 1.0))))
            for seg, prox, dist, axis in targets
        }
        self._ref = _Reference(poses, {b: k for k, b in enumerate(sk.bodies)})
        # scale and offset overlaying the user's joint centres on the avatar's (rotation fixed)
        avatar = np.array([self.rest_centres_mm[p.at] for p in self.pairs])
        user = np.array([self._rot @ self._user_centre(poses, p.body) * self._to_mm for p in self.pairs])
        ca, cu = avatar.mean(axis=0), user.mean(axis=0)
        scale = float(np.sum((avatar - ca) * (user - cu)) / np.sum((user - cu) ** 2))
        offset = ca - scale * cu
        distance = np.linalg.norm(scale * user + offset - avatar, axis=1)
        self.registration = Registration(
            reference,
            errors,
            scale,
            offset,
            {p.body: float(d) for p, d in zip(self.pairs, distance, strict=True)},
        )
        log.info(
            "%s registered to the avatar (map %s): axes within %.2f deg, scale %.3f, joint centres within %.1f mm",
            sk.path.name,
            self.body_map.name,
            max(errors.values(), default=0.0),
            scale,
            float(distance.max()),
        )

    def _user_centre(self, poses, body: str) -> np.ndarray:
        """(3,) m: the centre of ``body``'s joint to its parent in the user's ``poses``."""
        return poses.joint_centres_m[self._joint_index[self._user_joint[body]]]

    def _axis(self, poses, prox: str, dist: str) -> np.ndarray:
        """(3,) unit, avatar frame: from ``prox``'s joint centre to ``dist``'s in ``poses``."""
        u = self._rot @ (self._user_centre(poses, dist) - self._user_centre(poses, prox))
        return u / np.linalg.norm(u)

    # ---------------------------------------------------------------- driving
    def drive(self, values_si: Mapping[str, float]) -> DrivenPose:
        """The avatar's segment transforms for the user's coordinate values (SI, every
        coordinate, e.g. :meth:`Skeleton.resolve`), with what the model says each pair did."""
        poses = self.skeleton.forward_kinematics(values_si)
        ref, reg, a = self._ref, self.registration, self._rot
        k_mm = reg.scale * self._to_mm

        def placed(name):
            """A user body's (rotation there, rotation now, origin there m, origin now m), there
            being the registered pose."""
            if name == "ground":
                return np.eye(3), np.eye(3), np.zeros(3), np.zeros(3)
            k = ref.body[name]
            return ref.poses.rotations[k], poses.rotations[k], ref.poses.translations_m[k], poses.translations_m[k]

        def change(body, parent):
            """``body``'s change relative to ``parent`` since the registered pose, in the
            parent's frame there, and the parent's rotation there."""
            b0, b1, _, _ = placed(body)
            p0, p1, _, _ = placed(parent)
            return p1.T @ b1 @ b0.T @ p0, p0

        def in_avatar(c, p0):  # a change in a parent's frame at the registered pose -> avatar frame
            return a @ p0 @ c @ p0.T @ a.T

        n = len(self.segments)
        rot = np.empty((n, 3, 3))
        trans = np.empty((n, 3))
        chain_parts: dict[str, list[np.ndarray]] = {}
        for seg in self._order:
            i = self._index[seg]
            parent = self._avatar_parent[seg]
            c = self._centres_mm[i]
            delta = np.zeros(3)
            if seg in self.body_map.segments:
                body = self.body_map.segments[seg]
                g = in_avatar(*change(body, self._user_parent[body]))
                p0, p1, po0, po1 = placed(self._user_parent[body])
                local0 = p0.T @ (self._user_centre(ref.poses, body) - po0)
                local1 = p1.T @ (self._user_centre(poses, body) - po1)
                delta = k_mm * (a @ p0 @ (local1 - local0))
            elif seg in self._chain_of:
                shared, _ = self._chain_of[seg]
                whole, p0 = change(shared.body, self._user_parent[shared.body])
                g = in_avatar(self._chain_step(seg, whole, chain_parts), p0)
            else:
                g = np.eye(3)
            if parent is None:
                r = g
                root = self._user_centre(poses, self.body_map.segments[seg]) - self._user_centre(
                    ref.poses, self.body_map.segments[seg]
                )
                posed_c = c + k_mm * (a @ root)
            else:
                pr, pt = rot[self._index[parent]], trans[self._index[parent]]
                r = pr @ g
                posed_c = pr @ (c + delta) + pt
            rot[i] = r
            trans[i] = posed_c - r @ c
        # the body's change relative to the parent body, as the model says
        expected = np.array([in_avatar(*change(p.body, p.parent_body)) for p in self.pairs])
        centres = np.array([a @ self._user_centre(poses, p.body) * k_mm + reg.offset_mm for p in self.pairs])
        return DrivenPose(SegmentTransforms(self.segments, rot, trans), expected, centres)

    def _chain_step(self, seg: str, change: np.ndarray, parts: dict[str, list[np.ndarray]]) -> np.ndarray:
        """This chain segment's rotation relative to the previous one, in the shared body's
        parent frame at the registered pose; ``change``: the shared body's change relative to
        its parent there (``parts`` collects the steps taken so far, per shared body)."""
        shared, level = self._chain_of[seg]
        if level == 0:
            parts[shared.body] = []
        done = parts[shared.body]
        if level < len(shared.segments) - 1:
            d = Rotation.from_rotvec(
                np.asarray(shared.shares[level]) * Rotation.from_matrix(change).as_rotvec()
            ).as_matrix()
        else:  # the remainder: the chain's product is the body's change exactly
            d = _product(done).T @ change
        done.append(d)
        return d


def _product(parts: list[np.ndarray]) -> np.ndarray:
    """``parts[0] @ parts[1] @ ...`` (the identity for none)."""
    out = np.eye(3)
    for m in parts:
        out = out @ m
    return out


@dataclass(frozen=True, eq=False)
class _Reference:
    """The user's model at the registered pose (:class:`~iavca.skeleton.model.BodyPoses`), and
    body name -> index."""

    poses: object
    body: Mapping[str, int]


def _parents_first(segments, parent: Mapping[str, str | None]) -> list[str]:
    order, seen = [], set()

    def visit(s):
        if s in seen:
            return
        p = parent.get(s)
        if p is not None:
            visit(p)
        seen.add(s)
        order.append(s)

    for s in segments:
        visit(s)
    return order
