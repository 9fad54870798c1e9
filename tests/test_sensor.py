"""jaxhand.world.sensor: the simulated Kinect v2 against independent references (a plane at a known distance
and angle, a depth step), determinism under a seed, and ``ideal`` passing rendered frames through bit for bit."""
import math

import numpy as np
import pytest

from jaxhand.world import camera as C
from jaxhand.world import sensor
from jaxhand.world.sensor import SensorConfig

H, W = 240, 320
INTR = C.Intrinsics.from_fovy(math.radians(60.0), H, W)


def _plane(z0: float, tilt_deg: float = 0.0) -> np.ndarray:
    """z-depth of a plane through (0, 0, z0) whose normal is the optical axis tilted by tilt_deg about x."""
    t = math.radians(tilt_deg)
    n = np.array([0.0, math.sin(t), -math.cos(t)])
    uv = C.pixel_grid(H, W)
    rays = np.stack([(uv[..., 0] - INTR.cx) / INTR.fx, (uv[..., 1] - INTR.cy) / INTR.fy, np.ones((H, W))], -1)
    return (n[2] * z0 / (rays @ n)).astype(np.float32)


def _centre(a, half=20):
    return a[H // 2 - half:H // 2 + half, W // 2 - half:W // 2 + half]


def test_flat_plane_gives_the_configured_sigma():
    """Fronto-parallel plane at 1 m: sigma = 1.5 - 0.5 + 0.3 = 1.3 mm [F15] near the centre (0.8k samples, 5%)."""
    cfg = SensorConfig(name="t", axial_sigma_mm=(1.5, -0.5, 0.3))
    d = sensor.corrupt_depth(_plane(1.0), INTR, cfg, np.random.default_rng(0))
    err = (_centre(d).astype(np.float64) - _centre(_plane(1.0))) * 1000
    assert abs(err.mean()) < 0.1
    assert err.std() == pytest.approx(1.3, rel=0.05)
    # at 2 m: 1.5 - 1.0 + 1.2 = 1.7 mm
    d2 = sensor.corrupt_depth(_plane(2.0), INTR, cfg, np.random.default_rng(1))
    assert ((_centre(d2) - _centre(_plane(2.0))) * 1000).std() == pytest.approx(1.7, rel=0.05)


def test_noise_grows_with_incidence_and_towards_the_border():
    th = math.radians(60.0)
    want = 1.3 + 0.1 * th ** 2 / (math.pi / 2 - th) ** 2  # 1.7 mm at 1 m, 60 degrees [F15]
    plane = _plane(1.0, 60.0)
    theta = sensor.depth.incidence_angle(plane, INTR)
    assert np.degrees(_centre(theta, 2)).mean() == pytest.approx(60.0, abs=0.5)
    cfg = SensorConfig(name="t", axial_sigma_mm=(1.5, -0.5, 0.3), axial_angle_mm=0.1)
    d = sensor.corrupt_depth(plane, INTR, cfg, np.random.default_rng(2))
    err = (_centre(d, 10).astype(np.float64) - _centre(plane, 10)) * 1000  # z varies little over 20 px
    assert err.std() == pytest.approx(want, rel=0.08)
    # border gain 1: the corners' sigma is twice the centre's
    cfg = SensorConfig(name="t", axial_sigma_mm=(1.3, 0.0, 0.0), border_noise_gain=1.0)
    d = sensor.corrupt_depth(_plane(1.0), INTR, cfg, np.random.default_rng(3))
    uv = C.pixel_grid(H, W)
    r = np.hypot(uv[..., 0] - INTR.cx, uv[..., 1] - INTR.cy) / math.hypot(W / 2, H / 2)  # independent of the model
    outer = r > 0.9
    assert ((d[outer] - 1.0) * 1000 / (1 + r[outer] ** 2)).std() == pytest.approx(1.3, rel=0.05)
    assert ((d[outer] - 1.0) * 1000).std() == pytest.approx(1.3 * 1.9, rel=0.06)


def _step(near=1.0, far=1.2):
    d = np.full((H, W), far, np.float32)
    d[:, : W // 2] = near
    return d


@pytest.mark.parametrize("band", [1, 2, 3])
def test_a_discontinuity_gives_the_configured_invalid_band(band):
    cfg = SensorConfig(name="t", edge_band_px=band, edge_jump_m=0.02)
    d = sensor.corrupt_depth(_step(), INTR, cfg, np.random.default_rng(0))
    invalid_cols = np.flatnonzero((d == 0).all(axis=0))
    assert invalid_cols.tolist() == list(range(W // 2 - band, W // 2 + band))
    assert (d != 0).sum() == H * (W - 2 * band)
    # a step under the threshold is no discontinuity
    assert (sensor.corrupt_depth(_step(1.0, 1.015), INTR, cfg, np.random.default_rng(0)) > 0).all()


def test_flying_pixels_lie_between_foreground_and_background():
    cfg = SensorConfig(name="t", edge_band_px=1, flying_fraction=0.5)
    d = sensor.corrupt_depth(_step(), INTR, cfg, np.random.default_rng(4))
    band = d[:, W // 2 - 1:W // 2 + 1]
    flying = band[band > 0]
    assert flying.size == pytest.approx(0.5 * band.size, rel=0.15)
    assert flying.min() >= 1.0 and flying.max() <= 1.2 and flying.std() > 0.03


def test_grazing_dropout_bias_quantization():
    cfg = SensorConfig(name="t", grazing_max_deg=80.0)
    rows = slice(H // 2 - 10, H // 2 + 10)  # within 3 degrees of the tilt
    assert (sensor.corrupt_depth(_plane(1.0, 85.0), INTR, cfg, np.random.default_rng(0))[rows, 40:-40] == 0).all()
    assert (sensor.corrupt_depth(_plane(1.0, 75.0), INTR, cfg, np.random.default_rng(0))[rows, 40:-40] > 0).all()
    cfg = SensorConfig(name="t", dropout_prob=0.01)
    d = sensor.corrupt_depth(_plane(1.0), INTR, cfg, np.random.default_rng(0))
    assert (d == 0).mean() == pytest.approx(0.01, rel=0.15)
    cfg = SensorConfig(name="t", bias_mm_per_m=2.0, quantization_m=0.001)
    d = sensor.corrupt_depth(_plane(1.5), INTR, cfg, np.random.default_rng(0))
    assert np.allclose(_centre(d), 1.503, atol=1e-6)


def test_colour_shift_blur_and_noise():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (30, 40, 3)).astype(np.float64)
    s = sensor.colour.shift_image(img, 2.0, -1.0)
    np.testing.assert_allclose(s[2:-1, 2:], img[3:, :-2])  # out[v, u] = img[v + 1, u - 2]
    half = sensor.colour.shift_image(img, 0.5, 0.0)
    np.testing.assert_allclose(half[:, 1:], 0.5 * (img[:, :-1] + img[:, 1:]))
    b = sensor.colour.gaussian_blur(np.full((9, 9, 3), 7.0), 1.0)
    np.testing.assert_allclose(b, 7.0)
    rgb = np.full((64, 64, 3), 128, np.uint8)
    cfg = SensorConfig(name="t", rgb_noise=4.0, registration_px=1.5)
    out, (dx, dy) = sensor.corrupt_colour(rgb, cfg, np.random.default_rng(1))
    assert out.dtype == np.uint8 and out.astype(float).std() == pytest.approx(4.0, rel=0.1)
    assert math.hypot(dx, dy) <= 1.5


def _render_small():
    from jaxhand.world import scene as sc

    s = sc.sample_scene(np.random.default_rng([3, 1]), sc.small_config())
    return sc.render(s)


def test_same_seed_same_frame_and_ideal_is_bit_for_bit():
    f = _render_small()
    a = sensor.apply(f, "kinect_v2", [7, 1])
    b = sensor.apply(f, sensor.kinect_v2(), [7, 1])
    c = sensor.apply(f, "kinect_v2", [7, 2])
    assert a.sensor == "kinect_v2"
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.depth, c.depth)
    assert a.depth.dtype == np.float32 and a.depth.shape == f.depth.shape
    valid = (a.depth > 0) & (f.depth > 0)
    assert 0.9 < valid.mean() / (f.depth > 0).mean() < 1.0
    assert np.median(np.abs(a.depth[valid] - f.depth[valid])) < 0.005
    i = sensor.apply(f, "ideal", 0)
    assert i.sensor == "ideal" and i.registration_px == (0.0, 0.0)
    assert i.depth is f.depth and i.rgb is f.rgb  # the very arrays: bit for bit
    np.testing.assert_array_equal(_render_small().depth, f.depth)  # and the render itself is repeatable


def test_presets_and_validation():
    assert sensor.ideal().is_ideal and not sensor.kinect_v2().is_ideal
    assert set(sensor.PRESETS) == {"ideal", "kinect_v2"}
    assert sensor.default_config() == sensor.kinect_v2()
    sensor.kinect_v2().validate()
    with pytest.raises(ValueError, match="unknown sensor"):
        sensor.preset("kinect_v3")
    with pytest.raises(ValueError, match="dropout_prob"):
        SensorConfig(dropout_prob=2.0).validate()


def test_fill_holes_closes_thin_gaps_only():
    """jaxhand.perception.depth.fill_holes: random dropouts and a 2-px gap in a box close with values the
    neighbours hold (no blends across a step); a wide empty region and the depth outside the box stay."""
    from jaxhand.perception.depth import fill_holes

    d = _step()
    assert fill_holes(d, [10, 10, 300, 200], INTR) is d
    holes = d.copy()
    holes[np.random.default_rng(0).random(d.shape) < 0.05] = 0
    holes[:, W // 2 - 1:W // 2 + 1] = 0  # the band at the step
    holes[100:140, 20:60] = 0  # a wide region without readings
    out = fill_holes(holes, [10, 10, 300, 230], INTR)
    box = out[10:230, 10:300]
    assert set(np.unique(box).tolist()) <= {0.0, np.float32(1.0), np.float32(1.2)}
    assert (out[120, 30:50] == 0).all() and (out[:9] == holes[:9]).all()  # the box and a 1-px margin
    rest = out.copy()
    rest[96:144, 16:64] = 1.0  # the wide region and what two passes may close of its border
    assert (rest[10:230, 10:300] == 0).mean() < 0.012 < (holes[10:230, 10:300] == 0).mean()
