"""The largest-ellipsoid search that sizes the cavities and large organs (iavca.avatars.packing)."""

import numpy as np
import pytest

pv = pytest.importorskip("pyvista")

from iavca.avatars.packing import SkinDepth, Space, largest_ellipsoid  # noqa: E402
from iavca.avatars.primitives import Ellipsoid  # noqa: E402


@pytest.fixture(scope="module")
def ball():
    """A 'skin' that is a sphere of radius 100 mm about the origin."""
    sphere = pv.Sphere(radius=100.0, theta_resolution=60, phi_resolution=60)
    faces = np.asarray(sphere.faces).reshape(-1, 4)[:, 1:]
    return SkinDepth(np.asarray(sphere.points, float), faces, (-200.0, 200.0), half_width_mm=200.0)


def test_skin_depth_is_the_signed_distance(ball):
    # interpolated: exact to ~1 mm where the distance is smooth (not near the centre, where it
    # has a cone point)
    depth = ball(np.array([[50.0, 0.0, 0.0], [0.0, 0.0, 90.0], [0.0, -60.0, 60.0], [0.0, 0.0, 150.0]]))
    assert depth[0] == pytest.approx(-50.0, abs=1.5) and depth[1] == pytest.approx(-10.0, abs=1.5)
    assert depth[2] == pytest.approx(60.0 * 2**0.5 - 100.0, abs=1.5)
    assert depth[3] > 0.0  # off the grid counts as outside


def _surface(e: Ellipsoid) -> np.ndarray:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return e.centre + (d * e.semi_axes) @ e.axes.T


def test_the_largest_ellipsoid_in_a_ball_is_the_ball_less_its_clearance(ball):
    e = largest_ellipsoid(Space(ball, clearance_mm=10.0))
    volume = 4.0 / 3.0 * np.pi * np.prod(e.semi_axes)
    assert volume == pytest.approx(4.0 / 3.0 * np.pi * 90.0**3, rel=0.08)
    assert np.linalg.norm(_surface(e), axis=1).max() <= 90.0 + 1.0  # it fits


def test_obstacles_boxes_and_a_volume_cap_are_kept(ball):
    wall = Ellipsoid(np.array([0.0, 0.0, 0.0]), np.array([20.0, 95.0, 95.0]))
    e = largest_ellipsoid(Space(ball, clearance_mm=5.0, avoid=(wall,), margin_mm=3.0, box=((0.0, np.inf), None, None)))
    points = _surface(e)
    assert points[:, 0].min() >= 20.0 + 3.0 - 1.0  # right of the wall and its margin
    assert e.centre[0] > 40.0
    capped = largest_ellipsoid(Space(ball, clearance_mm=10.0), volume_cap_mm3=1.0e5)
    assert 4.0 / 3.0 * np.pi * np.prod(capped.semi_axes) <= 1.0e5 * (1 + 1e-9)


def test_no_room_gives_none(ball):
    assert largest_ellipsoid(Space(ball, clearance_mm=150.0)) is None


def test_an_anatomy_without_room_for_a_structure_is_refused_by_name(ball):
    from iavca.avatars.anatomy import AnatomyError, _required

    with pytest.raises(AnatomyError, match="there is no room for Skull in this body"):
        _required(largest_ellipsoid(Space(ball, clearance_mm=150.0)), "Skull")
    found = largest_ellipsoid(Space(ball, clearance_mm=10.0))
    assert _required(found, "Skull") is found


def test_lateral_clearance_narrows_the_ellipsoid_sideways_only(ball):
    plain = largest_ellipsoid(Space(ball, clearance_mm=10.0), tilt=False)
    narrow = largest_ellipsoid(Space(ball, clearance_mm=10.0, lateral_mm=20.0), tilt=False)
    assert narrow.semi_axes[0] < plain.semi_axes[0] - 10.0  # x faces sideways
    assert narrow.semi_axes[1:].min() > plain.semi_axes[1:].min() - 5.0  # y and z hardly change
    assert np.abs(_surface(narrow)[:, 0]).max() <= 100.0 - 10.0 - 20.0 + 1.0
