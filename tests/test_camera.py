"""Camera: validation, the LoD threshold of docs/design.md and its inverse, matrices and frustum."""

import math

import numpy as np
import pytest

from jaxstream.scene import FRUSTUM_PLANE_NAMES, Camera


def make(**changes):
    base = dict(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    base.update(changes)
    return Camera(**base)


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(eye=(0.0, np.nan, 5.0)), "eye must be finite"),
        (dict(target=(0.0, 0.0, np.inf)), "target must be finite"),
        (dict(up=(0.0, 1.0)), "up must be 3 numbers"),
        (dict(eye="abc"), "eye must be 3 numbers"),
        (dict(target=(0.0, 0.0, 5.0)), "eye and target must differ"),
        (dict(up=(0.0, 0.0, 0.0)), "zero vector"),
        (dict(up=(0.0, 0.0, -3.0)), "parallel to the view direction"),
        (dict(fov_y_degrees=0.0), r"fov_y_degrees must lie in \(0, 180\)"),
        (dict(fov_y_degrees=180.0), r"fov_y_degrees must lie in \(0, 180\)"),
        (dict(fov_y_degrees=float("nan")), r"fov_y_degrees must lie in \(0, 180\)"),
        (dict(height=0), "height must be positive"),
        (dict(width=-4), "width must be positive"),
        (dict(height=720.5), "height must be an int"),
        (dict(height=True), "height must be an int"),
        (dict(near=0.0), "near must be a positive"),
        (dict(near=float("inf")), "near must be a positive"),
        (dict(far=0.001), "far must be greater than near"),
    ],
)
def test_invalid_cameras_name_the_problem(changes, message):
    with pytest.raises(ValueError, match=message):
        make(**changes)


def test_camera_is_frozen_hashable_and_compares_by_value():
    a = make(eye=np.array([0, 0, 5]))
    b = make(eye=[0.0, 0.0, 5.0])
    assert a == b and hash(a) == hash(b)
    assert isinstance(a.eye, tuple) and all(isinstance(x, float) for x in a.eye)
    with pytest.raises(AttributeError):
        a.near = 1.0  # type: ignore[misc]
    assert a.replace(height=720).height == 720
    assert make(height=np.int64(720)).height == 720


def test_frame_vectors_are_orthonormal():
    cam = make(eye=(3.0, 2.0, 1.0), target=(-1.0, 0.5, 2.0), up=(0.1, 1.0, 0.2))
    basis = np.stack([cam.right, cam.true_up, cam.forward])
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(cam.right, cam.true_up), -cam.forward, atol=1e-12)  # right-handed
    assert cam.true_up @ np.array(cam.up) > 0


# ------------------------------------------------------------------ LoD threshold


def test_threshold_formula_of_spec_4():
    cam = make(fov_y_degrees=60.0, height=1000)
    assert cam.threshold() == pytest.approx(math.tan(math.radians(30.0)) / 1000)
    assert cam.threshold(2.5) == pytest.approx(2.5 * math.tan(math.radians(30.0)) / 1000)
    with pytest.raises(ValueError, match="pixel_error"):
        cam.threshold(0.0)


def test_pixel_error_of_inverts_threshold():
    cam = make(fov_y_degrees=50.0, height=1440)
    for pixels in (0.25, 1.0, 4.0):
        for distance in (0.5, 10.0, 1e4):
            # A cluster whose e * s / distance equals the threshold shows `pixels`.
            world_error = cam.threshold(pixels) * distance
            assert cam.pixel_error_of(world_error, distance) == pytest.approx(pixels, rel=1e-12)
    errors = np.array([1e-3, 2e-3])
    np.testing.assert_allclose(cam.pixel_error_of(errors, np.array([1.0, 2.0])), cam.pixel_error_of(1e-3, 1.0))
    # Distances below near are clamped like the traversal metric's.
    assert cam.pixel_error_of(1e-3, 0.0) == cam.pixel_error_of(1e-3, cam.near)


def test_pixel_error_matches_projected_size():
    """An error e taken as a radius covers 2 e pixels-per-unit: the projected diameter in pixels."""
    cam = make(fov_y_degrees=90.0, height=1000)
    distance, e = 10.0, 0.01
    pixels_per_unit = cam.height / (2.0 * distance * cam.tan_half_fov_y)
    assert cam.pixel_error_of(e, distance) == pytest.approx(2 * e * pixels_per_unit)


def test_lod_distance():
    cam = make(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), near=0.1)
    d = cam.lod_distance([[0, 0, -10], [0, 0, -1], [3, 4, 0]], [1.0, 5.0, 0.0])
    np.testing.assert_allclose(d, [9.0, 0.1, 5.0])
    assert cam.lod_distance([0, 0, -10], 1.0) == pytest.approx(9.0)


# ------------------------------------------------------------------ matrices and frustum


def test_view_matrix_maps_eye_to_origin_and_target_to_minus_z():
    cam = make(eye=(1.0, 2.0, 3.0), target=(4.0, -2.0, 3.0), up=(0.0, 0.0, 1.0))
    view = cam.view_matrix()
    np.testing.assert_allclose(view @ [1, 2, 3, 1], [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(view @ [4, -2, 3, 1], [0, 0, -5, 1], atol=1e-12)
    np.testing.assert_allclose(view[:3, :3] @ view[:3, :3].T, np.eye(3), atol=1e-12)


def test_projection_puts_the_frustum_corner_on_the_clip_corner():
    cam = make(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), fov_y_degrees=60.0, far=100.0)
    z = 7.0
    corner = [z * cam.tan_half_fov_y * cam.aspect, z * cam.tan_half_fov_y, -z, 1.0]
    clip = cam.projection_matrix() @ cam.view_matrix() @ corner
    np.testing.assert_allclose(clip[:2] / clip[3], [1.0, 1.0], atol=1e-12)
    near_point = cam.projection_matrix() @ [0, 0, -cam.near, 1]
    assert near_point[2] / near_point[3] == pytest.approx(-1.0)
    assert np.isfinite(make(far=math.inf).projection_matrix()).all()


def test_frustum_planes_and_sphere_test():
    cam = make(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), fov_y_degrees=90.0, width=1000, height=1000, far=50.0)
    planes = cam.frustum_planes()
    assert planes.shape == (6, 4) and len(FRUSTUM_PLANE_NAMES) == 6
    np.testing.assert_allclose(np.linalg.norm(planes[:, :3], axis=1), 1.0)
    centers = np.array(
        [
            [0, 0, -10],  # straight ahead
            [0, 0, 10],  # behind
            [20, 0, -10],  # far right of the 90-degree cone
            [10.5, 0, -10],  # just outside the right plane, but its radius reaches in
            [0, 0, -60],  # beyond far
            [0, 0, -0.001],  # in front of the near plane
        ]
    )
    radii = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(cam.spheres_visible(centers, radii), [True, False, False, True, False, False])
    # No far plane: everything ahead is visible.
    assert make(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0)).spheres_visible([0, 0, -1e9], 1.0)
