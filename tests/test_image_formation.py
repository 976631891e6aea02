"""The synthetic image-formation chain: each effect does what it says; the chain is what dbvio-run undoes."""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime.camera import CameraModel, CameraRemap
from dbvio_runtime.errors import InputError
from dbvio_train.data.synthetic import image_formation as imf
from dbvio_train.data.synthetic.render import Renderer
from dbvio_train.data.synthetic.world import make_sequence

VIRTUAL = CameraModel(128, 64, 74.24, 74.24, 63.5, 31.5, source="virtual")


def test_shot_noise_variance_scales_with_the_signal_and_read_noise_adds_a_floor():
    rng = np.random.default_rng(0)
    fw, g = 5000.0, 2.0
    var = {}
    for x in (0.1, 0.4):
        out = imf.sensor_noise(np.full((200, 200), x, np.float32), rng, fw, 0.0, g)
        assert abs(out.mean() - x) < 2e-3
        var[x] = out.var()
    np.testing.assert_allclose(var[0.4] / var[0.1], 4.0, rtol=0.08)  # Poisson: variance ~ mean
    np.testing.assert_allclose(var[0.1], 0.1 * g / fw, rtol=0.08)
    read = imf.sensor_noise(np.full((200, 200), 0.1, np.float32), rng, fw, 10.0, g).var()
    np.testing.assert_allclose(read - var[0.1], (10.0 * g / fw) ** 2, rtol=0.25)
    with pytest.raises(InputError):
        imf.sensor_noise(np.zeros((4, 4)), rng, 0.0, 1.0)


def _frame():
    seq = make_sequence("car", seconds=1.0, height=32, width=64, seed=2)
    cam = seq.camera
    rgb, depth = Renderer(seq.scene, seq.K, 32, 64).render_float(seq.T_world_cam[5])
    return seq, cam, imf.linearise(rgb), depth


def test_motion_blur_is_zero_for_a_still_camera_and_smooths_a_moving_one():
    seq, cam, lin, depth = _frame()
    still = imf.motion_blur(lin, depth, cam, [np.eye(4)] * 5)
    np.testing.assert_allclose(still, lin, atol=1e-6)
    moves = []
    for s in np.linspace(-0.5, 0.5, 5):  # 30 cm forward and a 3 degree yaw over the exposure
        T = np.eye(4)
        a = np.radians(3.0) * s
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[2, 3] = 0.3 * s
        moves.append(T)
    blurred = imf.motion_blur(lin, depth, cam, moves)
    grad = lambda im: np.abs(np.diff(im, axis=1)).mean()  # noqa: E731
    assert grad(blurred) < 0.8 * grad(lin)


def test_rolling_shutter_is_identity_when_still():
    seq, cam, lin, depth = _frame()
    out = imf.rolling_shutter(lin, depth, cam, np.repeat(np.eye(4)[None], lin.shape[0], 0))
    np.testing.assert_allclose(out, lin, atol=1e-6)


@pytest.mark.parametrize("model,coeffs", [("radtan", (-0.25, 0.06, 0.001, -0.001)),
                                          ("equidistant", (0.03, -0.01, 0.0, 0.0))])
def test_distortion_then_the_runtime_undistortion_round_trips_to_the_pinhole_view(model, coeffs):
    """Render through a distorted lens, undo it with dbvio-run's CameraRemap: the virtual camera's view."""
    seq = make_sequence("car", seconds=1.0, height=64, width=128, seed=3)
    virtual = seq.camera
    sensor = CameraModel(160, 80, 82.0, 82.0, 80.5, 39.0, model, coeffs)
    cover = imf.cover_camera(sensor, oversample=2.0)
    T = seq.T_world_cam[4]
    rgb_c, depth_c = Renderer(seq.scene, imf.render_K(cover), cover.height, cover.width).render_float(T)
    sensor_img = imf.distort(rgb_c, cover, sensor)
    sensor_depth = imf.distort(depth_c, cover, sensor, nearest=True)
    back = CameraRemap(sensor, virtual, oversample=1)
    got, got_d = back.frame(sensor_img), back.depth(sensor_depth)
    ref, ref_d = Renderer(seq.scene, seq.K, 64, 128).render_float(T)
    inner = np.zeros((64, 128), bool)
    inner[4:-4, 4:-4] = True
    assert back.coverage > 0.95
    err = np.abs(got - ref).mean(-1)[inner]
    assert np.median(err) < 0.03 and err.mean() < 0.06  # resampling blur only
    both = inner & (got_d > 0) & (ref_d > 0)
    # depth goes through two nearest-neighbour resamplings (up to a pixel's shift): on the ground,
    # whose depth changes ~2-3 % a row here, that is the whole error; a geometric error would be far larger
    rel = np.abs(got_d - ref_d)[both] / ref_d[both]
    assert np.median(rel) < 0.02 and np.mean(rel < 0.05) > 0.9


def test_grayscale_gives_equal_channels_and_jpeg_keeps_the_image():
    rng = np.random.default_rng(1)
    img = (rng.uniform(size=(32, 64, 3)) * 60 + np.linspace(0, 180, 64)[None, :, None]).astype(np.uint8)
    g = imf.to_grayscale(img)
    assert np.array_equal(g[..., 0], g[..., 1]) and np.array_equal(g[..., 1], g[..., 2])
    j = imf.jpeg(img, 50)
    assert j.shape == img.shape and 0 < np.abs(j.astype(int) - img).mean() < 25


def test_jpeg_decodes_as_the_runtime_decodes_a_compressed_frame():
    """The round trip decodes through ``dbvio_runtime.formats`` and gives exactly what OpenCV's own
    ``IMREAD_COLOR`` decode did before (colour and grey-replicated images, several qualities)."""
    import cv2

    rng = np.random.default_rng(2)
    img = (rng.uniform(size=(40, 72, 3)) * 90 + np.linspace(0, 160, 72)[None, :, None]).astype(np.uint8)
    for im in (img, imf.to_grayscale(img)):
        for q in (10, 50, 95):
            _, buf = cv2.imencode(".jpg", cv2.cvtColor(im, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
            ref = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            got = imf.jpeg(im, q)
            assert got.dtype == np.uint8 and np.array_equal(got, ref)


def test_vignetting_darkens_the_corners_only_and_gamma_round_trips():
    img = np.full((33, 65, 3), 0.5, np.float32)
    cam = CameraModel(65, 33, 40.0, 40.0, 32.0, 16.0)
    v = imf.vignette(img, 0.4, cam)
    assert v[16, 32, 0] == pytest.approx(0.5) and v[0, 0, 0] == pytest.approx(0.3, abs=1e-3)
    x = np.linspace(0, 1, 256, dtype=np.float32)
    np.testing.assert_array_equal(imf.gamma_encode(imf.linearise(x, 2.2), 2.2), np.round(x * 255).astype(np.uint8))


def test_sampler_families_are_seeded_recorded_and_disjoint():
    a = imf.sample_camera_and_imaging(np.random.default_rng(5), VIRTUAL, "train")
    b = imf.sample_camera_and_imaging(np.random.default_rng(5), VIRTUAL, "train")
    assert a == b and a.to_dict()["sensor"]["size_hw"] == [a.sensor.height, a.sensor.width]
    tr, od = imf.ImagingConfig.train(), imf.ImagingConfig.ood()
    for name in ("focal_scale", "exposure_ms", "read_noise_e", "full_well_e", "jpeg_quality", "gamma"):
        lo_t, hi_t = getattr(tr, name)
        lo_o, hi_o = getattr(od, name)
        assert hi_o < lo_t or lo_o > hi_t, name  # never drawn in training
    draws = [imf.sample_camera_and_imaging(np.random.default_rng(s), VIRTUAL, "ood") for s in range(20)]
    assert all(d.grayscale and d.readout_s > 0 and d.jpeg_quality > 0 for d in draws)
    assert {d.sensor.distortion for d in draws} == {"radtan", "equidistant"}
    with pytest.raises(InputError, match="family"):
        imf.sample_camera_and_imaging(np.random.default_rng(0), VIRTUAL, "test")


def test_make_sequence_with_imaging_keeps_the_default_and_records_the_sensor():
    plain = make_sequence("mav", seconds=1.0, height=32, width=64, seed=6)
    again = make_sequence("mav", seconds=1.0, height=32, width=64, seed=6, imaging=None)
    np.testing.assert_array_equal(plain.load_rgb(3), again.load_rgb(3))
    assert plain.imaging is None
    seq = make_sequence("mav", seconds=1.0, height=32, width=64, seed=6, imaging="ood")
    img, depth = seq.load_rgb(3), seq.load_depth(3)
    assert img.shape == (32, 64, 3) and depth.shape == (32, 64)
    assert np.array_equal(img[..., 0], img[..., 1])  # ood sensors are grey
    assert seq.imaging["family"] == "ood" and seq.sensor_camera.distortion != "none"
    assert seq.load_sensor_rgb(3).shape == (*seq.sensor_camera.size_hw, 3)
    assert (depth > 0).mean() > 0.5
    np.testing.assert_array_equal(img, make_sequence("mav", seconds=1.0, height=32, width=64, seed=6,
                                                     imaging="ood").load_rgb(3))  # deterministic


def test_a_recorded_imaging_chain_reads_back_as_drawn():
    """benchmarks/partial_view.py re-renders held-out drives from their results.json record: the record
    must give back the very sensor and chain that were drawn."""
    import json

    from benchmarks.partial_view import recorded_imaging

    for family in ("train", "ood"):
        p = imf.sample_camera_and_imaging(np.random.default_rng(11), VIRTUAL, family)
        assert recorded_imaging(json.loads(json.dumps(p.to_dict()))) == p


def test_a_stereo_pair_goes_through_one_imaging_chain():
    """A stereo rig with a drawn sensor: both cameras share the lens, grey sensor and exposure series,
    not their noise; the pair, remapped into the training camera, gives stereo depth close to the
    rendered one (what the stereo demo's OOD set trains none of and runs on)."""
    kw = dict(seconds=1.0, height=64, width=128, seed=5, stereo_baseline_m=0.54, stereo_depth=True)
    seq = make_sequence("car", imaging="ood", **kw)
    left, right = seq.load_rgb(4), seq.load_right_rgb(4)
    assert left.shape == right.shape == (64, 128, 3)
    assert np.array_equal(right[..., 0], right[..., 2])  # the right camera is the same grey sensor
    assert not np.array_equal(left, right)
    d, g = seq.load_depth(4), seq.rendered_depth(4)
    m = (d > 0) & (g > 1) & (g < 20)
    assert m.sum() > 0.5 * ((g > 1) & (g < 20)).sum()
    assert float(np.median(np.abs(d[m] - g[m]) / g[m])) < 0.3  # OOD imaging: ~0.15 measured (clean pair: ~0.04)
    again = make_sequence("car", imaging="ood", **kw)
    np.testing.assert_array_equal(again.load_right_rgb(4), right)  # deterministic
    np.testing.assert_array_equal(again.load_depth(4), d)


def test_the_two_cameras_of_a_chain_share_exposure_not_noise():
    from dbvio_train.data.synthetic.image_formation import ImageFormation

    params = imf.sample_camera_and_imaging(np.random.default_rng(3), VIRTUAL, "train")
    flat = lambda T, K, h, w: (np.full((h, w, 3), 0.5, np.float32), np.full((h, w), 5.0, np.float32))  # noqa: E731
    still = lambda t: np.repeat(np.eye(4)[None], len(np.atleast_1d(t)), 0)  # noqa: E731
    a = ImageFormation(params, VIRTUAL, flat, still, 10, noise_stream=2)
    b = ImageFormation(params, VIRTUAL, flat, still, 10, noise_stream=3)
    np.testing.assert_array_equal(a.brightness, b.brightness)
    fa, fb = a.sensor_frame(2, 0.2)[0].astype(float), b.sensor_frame(2, 0.2)[0].astype(float)
    assert not np.array_equal(fa, fb)
    assert abs(fa.mean() - fb.mean()) < 1.0  # one exposure: same mean level, different noise
    np.testing.assert_array_equal(a.sensor_frame(2, 0.2)[0], ImageFormation(params, VIRTUAL, flat, still, 10)
                                  .sensor_frame(2, 0.2)[0])  # the left camera's draws are unchanged
