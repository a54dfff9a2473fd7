"""CameraPath: the sample's text format, its errors, interpolation and fixed-frame playback."""

import numpy as np
import pytest

from jaxstream.scene import Camera, CameraPath, CameraPathError, Keyframe

SAMPLE = """smooth 1 loop 0 dur 10 ;
  {0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60} ;
  {5, 2, 0}, {0, 0, 0}, {0, 1, 0}, {60} ;
  {0, 2, -5}, {0, 0, 0}, {0, 1, 0}, {60}
"""


def square(smooth=False, loop=False, close=False, fov=None):
    corners = [(4, 1, 0), (0, 1, 4), (-4, 1, 0), (0, 1, -4)]
    if close:
        corners.append(corners[0])
    keys = tuple(Keyframe(c, (0, 0, 0), (0, 1, 0), fov) for c in corners)
    return CameraPath(keys, smooth=smooth, loop=loop)


def eyes(path, ts):
    return np.array([path.camera_at(t).eye for t in ts])


# ------------------------------------------------------------------ format


def test_parse_the_samples_example():
    path = CameraPath.parse(SAMPLE)
    assert path.smooth and not path.loop and path.duration == 10.0
    assert path.num_keyframes == 3 and path.num_segments == 2
    assert path.keyframes[1] == Keyframe((5, 2, 0), (0, 0, 0), (0, 1, 0), 60.0)


@pytest.mark.parametrize("multiline", [True, False])
def test_round_trip(multiline):
    rng = np.random.default_rng(0)
    keys = tuple(
        Keyframe(rng.normal(size=3) * 10.0 ** rng.integers(-6, 6), rng.normal(size=3) + 100.0, (0, 1, 0), fov)
        for fov in (None, 37.123456789, 90.0, None)
    )
    path = CameraPath(keys, smooth=True, loop=True, duration=2.5e-3)
    text = path.to_text(multiline=multiline)
    again = CameraPath.parse(text)
    assert again == path  # exact: floats are written with repr
    assert again.to_text(multiline=multiline) == text
    assert CameraPath.parse(SAMPLE).to_text() == SAMPLE


def test_comments_whitespace_bare_fov_and_missing_header():
    text = """# a path with comments
    {0,2,5},{0,0,0},{0,1,0}   # no fov: the default
    ;{5 , 2 , 0}
    ,
    {0, 0, 0}, {0, 1, 0}, 30.5 # a bare fov number
    ;;
    """
    path = CameraPath.parse(text, default_fov=50.0)
    assert (path.smooth, path.loop, path.duration) == (False, False, 10.0)
    assert [k.fov for k in path.keyframes] == [None, 30.5]
    assert path.camera_at(0.0).fov_y_degrees == 50.0 and path.camera_at(1.0).fov_y_degrees == 30.5
    # Header words in any order, and the header's ';' may be left out.
    other = CameraPath.parse("dur 3 loop 1 smooth 0 {0,2,5},{0,0,0},{0,1,0}")
    assert (other.smooth, other.loop, other.duration) == (False, True, 3.0)


def test_several_paths_in_one_text(tmp_path):
    a, b = square(smooth=True), square(loop=True, fov=70.0)
    text = CameraPath.format_all([a, b])
    assert CameraPath.parse_all(text) == [a, b]
    assert CameraPath.parse(text, index=1) == b
    file = tmp_path / "scene.camerapaths.txt"
    file.write_text(text)
    assert CameraPath.load(file, index=1) == b and CameraPath.load_all(file) == [a, b]
    with pytest.raises(CameraPathError, match="index 2 is out of range") as info:
        CameraPath.load(file, index=2)
    assert info.value.line is None
    a.save(tmp_path / "one.txt")
    assert CameraPath.load(tmp_path / "one.txt") == a


# ------------------------------------------------------------------ errors

GOOD = "{0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60}"


@pytest.mark.parametrize(
    "text, line, column, message",
    [
        ("", 1, 1, "no keyframes"),
        ("  # only a comment\n  ;\n", 3, 1, "no keyframes"),
        ("smooth 1 loop 0 dur 10 ;\n", 1, 1, "no keyframes"),
        ("smooth 1 ; " + GOOD + " ;\nloop 1 ;", 2, 1, "no keyframes"),  # the second path is empty
        ("smooth 1\nspeed 2 ;\n" + GOOD, 2, 1, "unknown header word 'speed'"),
        ("smooth 2 ;" + GOOD, 1, 8, "smooth expects 0 or 1"),
        ("loop 1 loop 0 ;" + GOOD, 1, 8, "given twice"),
        ("dur -1 ;" + GOOD, 1, 5, "dur must be positive"),
        ("dur ;" + GOOD, 1, 5, "missing value after 'dur'"),
        (GOOD + " ;\n  {5, 2, 0}, {0, 0, 0}, {0, 1.5.2, 0}", 2, 29, "bad number '1.5.2'"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {6O}", 1, 35, "bad number '6O'"),
        ("{0, 2, 5}, {0, 0, 0}, {0, nan, 0}", 1, 27, "non-finite value 'nan'"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1e999, 0}", 1, 27, "non-finite value '1e999'"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0, 0}", 1, 23, "up vector has 4 components, expected 3"),
        ("{0, 2}, {0, 0, 0}, {0, 1, 0}", 1, 1, "eye vector has 2 components"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60, 1}", 1, 34, "fov vector has 2 components, expected 1"),
        ("{0, 2, 5, {0, 0, 0}, {0, 1, 0}", 1, 11, "missing '}' to close the eye vector opened at line 1, column 1"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0 ;\n" + GOOD, 1, 32, "missing '}' to close the up vector"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0", 1, 31, "missing '}'"),
        ("0, 2, 5}, {0, 0, 0}, {0, 1, 0}", 1, 1, "expected '{' to start a keyframe"),
        ("{0, 2, 5}, 0, 0, 0}, {0, 1, 0}", 1, 12, "expected '{' to start the center vector"),
        ("{0, 2, 5} {0, 0, 0}, {0, 1, 0}", 1, 11, "expected ',' after the eye vector"),
        ("{0 2 5}, {0, 0, 0}, {0, 1, 0}", 1, 4, "expected ',' or '}' in the eye vector"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60} {1, 2, 3}", 1, 39, "expected ';' after a keyframe"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {180}", 1, 34, r"fov must lie in \(0, 180\)"),
        ("\n\n   {1, 2, 3}, {1, 2, 3}, {0, 1, 0}", 3, 4, "eye and center must differ"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 2, 5}", 1, 1, "parallel to the view direction"),
        ("{0, 2, 5}, {0, 0, 0}, {0, 1, 0},", 1, 33, "expected a number for the fov"),
    ],
)
def test_errors_give_line_and_column(text, line, column, message):
    with pytest.raises(CameraPathError, match=message) as info:
        CameraPath.parse(text)
    assert (info.value.line, info.value.column) == (line, column), str(info.value)
    assert isinstance(info.value, ValueError)
    assert f"line {line}, column {column}" in str(info.value)


def test_file_errors(tmp_path):
    missing = tmp_path / "nope.txt"
    with pytest.raises(CameraPathError, match="not found") as info:
        CameraPath.load(missing)
    assert info.value.line is None and str(missing) in str(info.value)
    bad = tmp_path / "bad.txt"
    bad.write_text("smooth 1 ;\n{0, 2, 5}, {0, 0, 0}, {0, x, 0}\n")
    with pytest.raises(CameraPathError, match=r"bad\.txt: line 2, column 27: bad number 'x'"):
        CameraPath.load(bad)


def test_constructor_validation():
    with pytest.raises(ValueError, match="at least one keyframe"):
        CameraPath(())
    with pytest.raises(ValueError, match="duration"):
        square().replace(duration=0.0)
    with pytest.raises(ValueError, match="fov"):
        Keyframe((0, 0, 1), (0, 0, 0), (0, 1, 0), fov=0.0)


# ------------------------------------------------------------------ interpolation


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("loop", [False, True])
def test_keys_are_hit_exactly_by_fixed_frames(smooth, loop):
    path = square(smooth=smooth, loop=loop)
    segments = path.num_segments
    assert segments == (4 if loop else 3)
    n_frames = 7 * segments + 1  # every 7th frame lands on a key, through f / (N - 1) rounding
    cams = path.cameras(n_frames)
    for k in range(segments + 1):
        key = path.keyframes[k % 4]
        cam = cams[7 * k]
        assert cam.eye == key.eye and cam.target == key.center
    assert cams[0].eye == path.keyframes[0].eye
    assert cams[-1].eye == path.keyframes[0 if loop else -1].eye


def test_linear_interpolation_is_piecewise_linear():
    path = square()
    np.testing.assert_allclose(path.camera_at(1 / 6).eye, [2, 1, 2])  # half way along segment 0
    np.testing.assert_allclose(path.camera_at(0.5).eye, [-2, 1, 2])
    ts = np.linspace(0, 1 / 3, 5)
    np.testing.assert_allclose(np.diff(eyes(path, ts), 2, axis=0), 0, atol=1e-12)


def test_catmull_rom_passes_through_keys_and_has_the_right_tangents():
    path = square(smooth=True)
    h = 1e-6
    for k, t in enumerate([0.0, 1 / 3, 2 / 3, 1.0]):
        np.testing.assert_allclose(path.camera_at(t).eye, path.keyframes[k].eye, atol=1e-12)
        if 0 < k < 3:
            # Continuous through the key, with tangent (p[k+1] - p[k-1]) / 2 per segment.
            left, right = eyes(path, [t - h, t + h])
            tangent = np.subtract(path.keyframes[k + 1].eye, path.keyframes[k - 1].eye) / 2
            np.testing.assert_allclose((right - left) / (2 * h) / 3, tangent, atol=1e-4)
    # Mid-segment value of the uniform Catmull-Rom spline, by hand: (-p0 + 9 p1 + 9 p2 - p3) / 16.
    p = np.array([k.eye for k in path.keyframes], dtype=float)
    np.testing.assert_allclose(path.camera_at(0.5).eye, (-p[0] + 9 * p[1] + 9 * p[2] - p[3]) / 16)
    # Open ends repeat the end key as the missing neighbour.
    np.testing.assert_allclose(path.camera_at(1 / 6).eye, (-p[0] + 9 * p[0] + 9 * p[1] - p[2]) / 16)
    # It is not the linear path between keys.
    assert not np.allclose(path.camera_at(0.5).eye, square().camera_at(0.5).eye)


def test_loop_wraps_segments_and_catmull_rom_neighbours():
    for smooth in (False, True):
        path = square(smooth=smooth, loop=True)
        p = np.array([k.eye for k in path.keyframes], dtype=float)
        assert path.camera_at(1.0) == path.camera_at(0.0)
        assert path.camera_at(1.25) == path.camera_at(0.25)  # positions beyond 1 wrap
        closing = path.camera_at(7 / 8).eye  # mid of the segment from the last key to the first
        expected = (p[3] + p[0]) / 2 if not smooth else (-p[2] + 9 * p[3] + 9 * p[0] - p[1]) / 16
        np.testing.assert_allclose(closing, expected)
        if smooth:  # neighbours wrap: the tangent at key 0 is (p[1] - p[3]) / 2
            h = 1e-6
            left, right = eyes(path, [1.0 - h, h])
            np.testing.assert_allclose((right - left) / (2 * h) / 4, (p[1] - p[3]) / 2, atol=1e-4)
    # A loop authored with the last key equal to the first: that key is the join.
    closed = square(smooth=True, loop=True, close=True)
    assert closed.num_keyframes == 5 and closed.num_segments == 4
    for t in np.linspace(0, 1, 9):
        np.testing.assert_allclose(closed.camera_at(t).eye, square(smooth=True, loop=True).camera_at(t).eye)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        square().camera_at(1.5)


def test_up_and_fov_are_interpolated():
    keys = (
        Keyframe((0, 0, 5), (0, 0, 0), (0, 1, 0), 30.0),
        Keyframe((0, 0, 5), (0, 0, 0), (1, 0, 0), 90.0),
    )
    path = CameraPath(keys)
    mid = path.camera_at(0.5)
    assert mid.fov_y_degrees == pytest.approx(60.0)
    np.testing.assert_allclose(mid.true_up, np.array([1, 1, 0]) / np.sqrt(2))
    assert CameraPath(keys, smooth=True).camera_at(0.5).fov_y_degrees == pytest.approx(60.0)


def test_fixed_frame_mapping():
    np.testing.assert_array_equal(CameraPath.positions(5), [0, 0.25, 0.5, 0.75, 1])
    np.testing.assert_array_equal(CameraPath.positions(1), [0])
    with pytest.raises(ValueError, match="n_frames"):
        CameraPath.positions(0)
    path = square(smooth=True, loop=True)
    cams = path.cameras(9, height=720, width=1280, near=0.5)
    assert cams == [path.camera_at(f / 8, height=720, width=1280, near=0.5) for f in range(9)]
    assert cams[0].height == 720 and cams[0].near == 0.5
    assert path.cameras(1) == [path.camera_at(0.0)]
    samples = path.sample(9)
    np.testing.assert_array_equal(samples["eye"], [c.eye for c in cams])
    assert samples["up"].shape == (9, 3) and samples["fov_y_degrees"].shape == (9,)
    # Real-time playback: seconds over the duration.
    assert path.camera_at_time(path.duration / 4) == path.camera_at(0.25)
    assert square().camera_at_time(99.0) == square().camera_at(1.0)


def test_a_single_keyframe_is_a_still_camera():
    still = CameraPath.still((1, 2, 3), (0, 0, 0), fov=30.0)
    assert still.num_segments == 0
    cams = still.cameras(4)
    assert all(c == Camera((1, 2, 3), (0, 0, 0), (0, 1, 0), 30.0) for c in cams)
    assert CameraPath.parse(still.to_text()) == still


# ------------------------------------------------------------------ generators


def test_orbit():
    center = np.array([1.0, 2.0, 3.0])
    orbit = CameraPath.orbit(center, radius=10.0, height=4.0, keyframes=16)
    assert orbit.loop and orbit.smooth and orbit.num_keyframes == 16
    for cam in orbit.cameras(33):
        offset = np.subtract(cam.eye, center)
        assert np.hypot(offset[0], offset[2]) == pytest.approx(10.0, rel=2e-3)  # Catmull-Rom on 16 keys
        assert offset[1] == pytest.approx(4.0)
        np.testing.assert_allclose(cam.target, center)
    assert orbit.camera_at(1.0) == orbit.camera_at(0.0)
    half = CameraPath.orbit(center, 10.0, 0.0, turns=0.5, keyframes=8)
    assert not half.loop
    np.testing.assert_allclose(half.camera_at(1.0).eye, center + [-10, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="radius"):
        CameraPath.orbit(center, 0.0, 1.0)


def test_flythrough_sees_far_mid_and_near():
    lo, hi = np.array([-10.0, 0.0, -6.0]), np.array([10.0, 2.0, 6.0])
    path = CameraPath.flythrough(lo, hi)
    assert path.smooth and not path.loop
    radius = np.linalg.norm(hi - lo) / 2
    cams = path.cameras(200)
    # Distance from the eye to the box.
    gaps = np.array([np.linalg.norm(np.maximum(0, np.maximum(lo - c.eye, c.eye - hi))) for c in cams])
    assert gaps[0] > 3 * radius and gaps[-1] > 4 * radius  # starts and ends far away
    assert gaps.min() < 0.1 * radius  # passes close to the geometry
    assert ((gaps > 0.5 * radius) & (gaps < 2 * radius)).any()  # and mid-range views
    # The far views look at the scene's centre.
    for cam in (cams[0], cams[-1]):
        np.testing.assert_allclose(cam.target, (lo + hi) / 2)
    # Near views look down at it.
    assert all(c.forward[1] < 0 for c in cams)
    assert CameraPath.parse(path.to_text()) == path
