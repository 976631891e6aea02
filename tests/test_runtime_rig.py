"""Real sensors through the runtime: the manifest's virtual camera / frame interval / depth
normalisation, grey frames, the camera remap, the sequence's own T_body_cam and clock offset,
frame-rate matching, and ``dbvio-run --depth given|stereo|onnx:...`` / ``--camchain``."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_runtime import Odometer, OdometerOptions  # noqa: E402
from dbvio_runtime.camera import MIN_VIEW_COVERAGE, CameraModel, CameraRemap, PartialViewWarning  # noqa: E402
from dbvio_runtime.cli import main as run_main  # noqa: E402
from dbvio_runtime.cli import parse_depth_mode, run_sequence  # noqa: E402
from dbvio_runtime.errors import CameraMismatchError, DbvioRuntimeError, FrameRateError, InputError  # noqa: E402
from dbvio_runtime.imu import gravity_alignment  # noqa: E402
from dbvio_runtime.preprocess import DepthNormalisation, preprocess_rgb  # noqa: E402
from dbvio_runtime.sequence_rig import decimation_factor, euroc_rig  # noqa: E402
from dbvio_runtime.trajectory_io import read_tum  # noqa: E402
from dbvio_train.data.rig import rig_meta  # noqa: E402
from dbvio_train.data.synthetic import make_sequence, write_euroc  # noqa: E402
from runtime_streams import tiny_model, torch_threads  # noqa: E402
from test_data_kitti import kitti00  # noqa: E402,F401  (fixture)

H, W = 32, 64


@pytest.fixture(scope="module")
def train_seq():
    """The 'training' data: a 10 Hz car drive at 64x128 (the model's input is 32x64)."""
    return make_sequence("car", seconds=1.0, height=64, width=128, seed=21)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, train_seq):
    """A tiny DGF model with its own depth normalisation, exported with the training rig's meta."""
    from dbvio_export.to_onnx import export_model

    model = tiny_model(seed=3, depth_min_m=0.7, depth_max_m=60.0)
    meta = {"dataset": "synthetic (tests)", **rig_meta([train_seq], H, W, model.cfg.depth_normalisation)}
    with torch_threads(1):
        return export_model(model, tmp_path_factory.mktemp("rig") / "model", exporter="torchscript", meta=meta)


def test_manifest_records_camera_interval_and_the_models_normalisation(model_dir, train_seq, tmp_path):
    from dbvio_runtime.manifest import Manifest
    from dbvio_export.to_onnx import export_model

    m = Manifest.load(model_dir)
    assert m.camera == train_seq.camera.scaled(H, W)
    assert m.camera.cx == pytest.approx((63.5 + 0.5) / 2 - 0.5)  # OpenCV pixel centres, scaled
    assert m.frame_interval_s == pytest.approx(0.1)
    assert m.depth_normalisation == DepthNormalisation(0.7, 60.0)  # the model's, not the class defaults
    # a meta normalisation that disagrees with the model's is an error, not silently used
    with pytest.raises(ValueError, match="disagrees"):
        export_model(tiny_model(seed=3), tmp_path / "m2", exporter="torchscript",
                     meta={"depth_normalisation": {"min_depth_m": 0.7, "max_depth_m": 60.0}})


def test_preprocess_depth_has_no_default_normalisation():
    from dbvio_runtime.preprocess import preprocess_depth

    with pytest.raises(TypeError):
        preprocess_depth(np.ones((16, 16), np.float32), 8, 8)  # noqa -- the argument is required
    with pytest.raises(InputError, match="DepthNormalisation"):
        preprocess_depth(np.ones((16, 16), np.float32), 8, 8, None)


def _imu_blocks(seq):
    t_imu = seq.imu[:, 0]
    start = 0
    for t in seq.times_s:
        end = int(np.searchsorted(t_imu, t, side="left")) + 1
        yield seq.imu[start:end]
        start = end


def test_grey_frames_are_replicated(model_dir, train_seq):
    runs = {}
    for kind in ("rgb", "hw", "hw1"):
        odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1))
        poses = []
        for i, block in zip(range(5), _imu_blocks(train_seq)):
            grey = train_seq.load_rgb(i)[..., 1]
            frame = {"rgb": np.repeat(grey[..., None], 3, 2), "hw": grey, "hw1": grey[..., None]}[kind]
            poses.append(odo.step(frame, block, timestamp=float(train_seq.times_s[i]),
                                  depth=train_seq.load_depth(i)).pose)
        runs[kind] = np.array(poses)
    np.testing.assert_array_equal(runs["hw"], runs["rgb"])
    np.testing.assert_array_equal(runs["hw1"], runs["rgb"])
    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1))
    with pytest.raises(InputError, match="uint8"):  # the other validation rules still hold
        odo.step(np.zeros((64, 128), np.float32), train_seq.imu[:5], timestamp=0.0, depth=train_seq.load_depth(0))


def test_remap_shows_the_network_the_virtual_cameras_view(model_dir, train_seq):
    """A distorted, differently sized camera: with the remap the network input matches the virtual
    camera's rendering; resized without it, it does not."""
    # render the scene in a high-res pinhole camera with the virtual camera's field of view, then
    # warp it into a 'real' camera with barrel distortion, another focal length and resolution
    virt = train_seq.camera
    hi = virt.scaled(256, 512)
    from dbvio_train.data.synthetic.render import render_frame

    K_hi = hi.K.copy()
    K_hi[:2, 2] += 0.5  # the renderer's corner-origin convention
    img_hi, _ = render_frame(train_seq.scene, train_seq.T_world_cam[0], K_hi, 256, 512)
    real = CameraModel(200, 120, 80.0, 80.5, 101.0, 58.0, "radtan", (-0.2, 0.04, 0.001, -0.0005))
    real_img = CameraRemap(hi, real, oversample=1).frame(img_hi)  # what the real camera sees

    def net_input(odo, frame):
        odo.reset()
        odo.step(frame, train_seq.imu[:60], timestamp=0.0, depth=np.full(frame.shape[:2], 5.0, np.float32))
        return odo.state().prev_rgb

    ideal = preprocess_rgb(train_seq.load_rgb(0), H, W)
    with_remap = net_input(Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), camera=real), real_img)
    without = net_input(Odometer.from_dir(model_dir, options=OdometerOptions(threads=1)), real_img)
    seen = np.abs(with_remap).sum(0) > 0  # the real camera sees most, not all, of the virtual view
    assert seen.mean() > 0.6
    err_remap = np.abs(with_remap - ideal)[:, seen].mean()
    err_plain = np.abs(without - ideal)[:, seen].mean()
    assert err_remap < 0.03 and err_plain > 2.5 * err_remap, (err_remap, err_plain)
    # a frame of another resolution than the calibrated one is refused, naming both sizes
    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), camera=real)
    with pytest.raises(CameraMismatchError, match="200x120"):
        odo.step(train_seq.load_rgb(0), train_seq.imu[:60], timestamp=0.0, depth=train_seq.load_depth(0))


def test_a_camera_that_sees_part_of_the_virtual_view_is_warned_about(model_dir, train_seq):
    """A narrower lens leaves the rest of every remapped frame black, which the network never saw
    (36-43 % t_rel against 11-12 % with the whole view, README): the odometer warns, naming the
    fraction; a wider lens, which sees all of it, does not."""
    import warnings

    virt = train_seq.camera
    narrow = CameraModel(virt.width, virt.height, virt.fx * 1.3, virt.fy * 1.3, virt.cx, virt.cy, source="narrow.yaml")
    wide = CameraModel(virt.width, virt.height, virt.fx * 0.8, virt.fy * 0.8, virt.cx, virt.cy)
    expected = CameraRemap(narrow, virt).coverage
    assert 0.5 < expected < MIN_VIEW_COVERAGE and CameraRemap(wide, virt).coverage == 1.0
    with pytest.warns(PartialViewWarning, match=r"narrow\.yaml.* sees 59 %") as rec:
        odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), camera=narrow)
    assert rec[0].message.coverage == odo.rig.remap.coverage == pytest.approx(expected, abs=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PartialViewWarning)
        Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), camera=wide)


def test_camera_needs_a_manifest_camera(tmp_path):
    from runtime_streams import exported_tiny

    _, old_dir = exported_tiny(tmp_path, name="no_camera")  # no rig meta: no virtual camera recorded
    with pytest.raises(CameraMismatchError, match="re-export"):
        Odometer.from_dir(old_dir, options=OdometerOptions(threads=1), camera=CameraModel(64, 32, 50, 50, 31.5, 15.5))


def test_rig_extrinsics_and_clock_offset(model_dir, train_seq):
    from dbvio_runtime.geometry import se3_from_rt, so3_exp

    T_other = se3_from_rt(so3_exp([0.3, -0.2, 0.1]) @ train_seq.T_bc[:3, :3], [0.0, 0.1, 0.2])
    block = train_seq.imu[:40]
    a = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1))
    b = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), T_body_cam=T_other, time_offset_s=0.25)
    ra = a.step(train_seq.load_rgb(0), block, timestamp=0.1, depth=train_seq.load_depth(0))
    rb = b.step(train_seq.load_rgb(0), block, timestamp=0.1, depth=train_seq.load_depth(0))
    g = gravity_alignment(block[:, 4:7])
    np.testing.assert_allclose(ra.attitude, g @ train_seq.T_bc[:3, :3], atol=1e-12)  # the manifest's rig
    np.testing.assert_allclose(rb.attitude, g @ T_other[:3, :3], atol=1e-12)  # the given rig
    assert rb.timestamp == pytest.approx(0.35)  # camera time + offset = IMU clock
    with pytest.raises(InputError, match="orthonormal"):
        Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), T_body_cam=np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="time_offset_s"):
        Odometer.from_dir(model_dir, options=OdometerOptions(threads=1), time_offset_s=float("nan"))


def test_decimation_factor():
    t20 = np.arange(50) * 0.05
    assert decimation_factor(t20, 0.1) == 2
    assert decimation_factor(np.arange(50) * 0.1, 0.1) == 1
    assert decimation_factor(t20, None) == 1
    with pytest.raises(FrameRateError, match="training interval"):
        decimation_factor(np.arange(50) * 0.2, 0.1)  # slower than training: cannot be matched
    with pytest.raises(FrameRateError):
        decimation_factor(np.arange(50) / 15.0, 0.1)  # 15 Hz for a 10 Hz model: no whole factor


def test_parse_depth_mode():
    assert parse_depth_mode("stereo") == ("stereo", None, None)
    assert parse_depth_mode("onnx:/m/d.onnx") == ("onnx", "/m/d.onnx", "depth_anything_v2")
    assert parse_depth_mode("onnx:/m/d.onnx:metric3d") == ("onnx", "/m/d.onnx", "metric3d")
    assert parse_depth_mode("onnx:C:/m/d.onnx") == ("onnx", "C:/m/d.onnx", "depth_anything_v2")
    with pytest.raises(DbvioRuntimeError, match="given, stereo or onnx"):
        parse_depth_mode("lidar")


# ---------------------------------------------------------------------- dbvio-run on sequences
def _write(seq, path, drop=()):
    import shutil

    write_euroc(seq, path)
    for d in drop:
        shutil.rmtree(path / "mav0" / d)
    return path


def test_dbvio_run_rate_matching_equals_the_training_rate_run(model_dir, tmp_path):
    """A 20 Hz camera (same motion, same 100 Hz IMU) run with every 2nd frame gives exactly the
    10 Hz sequence's trajectory; with --keep-rate it does not."""
    s10 = make_sequence("car", seconds=1.5, height=64, width=128, seed=8)
    s20 = make_sequence("car", seconds=1.5, height=64, width=128, seed=8, frame_rate_hz=20.0, imu_per_frame=5)
    np.testing.assert_array_equal(s10.imu, s20.imu)
    d10, d20 = _write(s10, tmp_path / "s10"), _write(s20, tmp_path / "s20")
    t10, P10 = run_sequence(model_dir, d10, threads=1, quiet=True).trajectory
    t20, P20 = run_sequence(model_dir, d20, threads=1, quiet=True).trajectory
    np.testing.assert_allclose(t20, t10, atol=1e-9)
    np.testing.assert_allclose(P20, P10, atol=1e-6)
    t_all, _ = run_sequence(model_dir, d20, threads=1, quiet=True, match_rate=False).trajectory
    assert len(t_all) == len(s20)
    s5 = make_sequence("car", seconds=1.5, height=64, width=128, seed=8, frame_rate_hz=5.0, imu_per_frame=20)
    with pytest.raises(FrameRateError):
        run_sequence(model_dir, _write(s5, tmp_path / "s5"), threads=1, quiet=True)


def test_dbvio_run_uses_the_sequences_own_rig(model_dir, tmp_path):
    """A sequence from the MAV rig (other T_body_cam) runs with its sensor.yaml extrinsics."""
    mav = make_sequence("mav", seconds=0.6, height=64, width=128, seed=2, frame_rate_hz=10.0, imu_per_frame=20)
    assert not np.allclose(mav.T_bc, Odometer.from_dir(model_dir, options=OdometerOptions(threads=1)).T_body_cam)
    odo = run_sequence(model_dir, _write(mav, tmp_path / "mav"), threads=1, quiet=True)
    np.testing.assert_allclose(odo.T_body_cam, mav.T_bc, atol=1e-9)
    assert odo.camera == mav.camera  # remapped (here: the identity, same camera as training)


def test_dbvio_run_depth_modes_and_stereo_end_to_end(model_dir, tmp_path, capsys):
    seq = make_sequence("car", seconds=1.0, height=64, width=128, seed=4, stereo_baseline_m=0.54)
    stereo_dir = _write(seq, tmp_path / "st", drop=("depth0",))
    out = tmp_path / "traj.txt"
    # default with cam1 and no depth0: stereo
    assert run_main([str(model_dir), str(stereo_dir), "--out", str(out), "--quiet", "--threads", "1"]) == 0
    t, P = read_tum(out)
    assert len(t) == len(seq) and np.all(np.isfinite(P))
    auto = P
    assert run_main([str(model_dir), str(stereo_dir), "--out", str(out), "--quiet", "--depth", "stereo"]) == 0
    np.testing.assert_allclose(read_tum(out)[1], auto, atol=1e-9)
    # matching at half resolution is another depth map, so another trajectory
    assert run_main([str(model_dir), str(stereo_dir), "--out", str(out), "--quiet", "--stereo-scale", "0.5"]) == 0
    assert np.abs(read_tum(out)[1] - auto).max() > 1e-7
    # stereo depth differs from rendered depth, so the trajectory does too (depth reaches the network)
    full_dir = _write(seq, tmp_path / "full")
    run_main([str(model_dir), str(full_dir), "--out", str(out), "--quiet", "--depth", "given"])
    given = read_tum(out)[1]
    assert np.abs(given - auto).max() > 1e-6
    # errors name the options
    mono_dir = _write(seq, tmp_path / "mono", drop=("depth0", "cam1"))
    assert run_main([str(model_dir), str(mono_dir), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--depth onnx:PATH" in err and "depth0" in err and "cam1" in err
    assert run_main([str(model_dir), str(stereo_dir), "--out", str(out), "--quiet", "--depth", "given"]) == 2
    assert "no mav0/depth0" in capsys.readouterr().err
    (stereo_dir / "mav0" / "cam1" / "sensor.yaml").unlink()
    assert run_main([str(model_dir), str(stereo_dir), "--out", str(out), "--quiet", "--depth", "stereo"]) == 2
    assert "calibration" in capsys.readouterr().err


def _camchain_for(seq, shift_s: float) -> str:
    """A Kalibr camchain-imucam.yaml describing the synthetic rig (T_cam_imu = inv(T_bc))."""
    from dbvio_runtime.geometry import se3_inverse

    cam = seq.camera

    def mat(T):
        return "".join("  - [" + ", ".join(f"{v:.15g}" for v in row) + "]\n" for row in T)

    text = ("cam0:\n  T_cam_imu:\n" + mat(se3_inverse(seq.T_bc)) + "  camera_model: pinhole\n"
            f"  intrinsics: [{cam.fx}, {cam.fy}, {cam.cx}, {cam.cy}]\n  distortion_model: radtan\n"
            "  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n"
            f"  resolution: [{cam.width}, {cam.height}]\n  timeshift_cam_imu: {shift_s}\n")
    if seq.T_right_left is not None:
        text += ("cam1:\n  T_cn_cnm1:\n" + mat(seq.T_right_left) + "  camera_model: pinhole\n"
                 f"  intrinsics: [{cam.fx}, {cam.fy}, {cam.cx}, {cam.cy}]\n  distortion_model: none\n"
                 f"  resolution: [{cam.width}, {cam.height}]\n")
    return text


def test_dbvio_run_camchain_time_shift(model_dir, tmp_path):
    """Camera timestamps written 30 ms early (camera clock behind the IMU's) with Kalibr's
    timeshift_cam_imu = +0.03 give the trajectory of the synchronised sequence, in the IMU clock."""
    seq = make_sequence("car", seconds=1.0, height=64, width=128, seed=6, stereo_baseline_m=0.5)
    ref_dir = _write(seq, tmp_path / "ref")
    t_ref, P_ref = run_sequence(model_dir, ref_dir, threads=1, quiet=True).trajectory
    shifted = _write(seq, tmp_path / "shifted")
    for cam in ("cam0", "cam1", "depth0"):
        csv = shifted / "mav0" / cam / "data.csv"
        lines = csv.read_text().splitlines()
        rows = [f"{int(r.split(',')[0]) - 30_000_000},{r.split(',')[1]}" for r in lines[1:]]
        csv.write_text("\n".join([lines[0], *rows]) + "\n")
    chain = tmp_path / "camchain-imucam.yaml"
    chain.write_text(_camchain_for(seq, 0.03))
    odo = run_sequence(model_dir, shifted, threads=1, quiet=True, camchain=chain)
    t, P = odo.trajectory
    np.testing.assert_allclose(t, t_ref, atol=1e-6)
    np.testing.assert_allclose(P, P_ref, atol=1e-5)
    np.testing.assert_allclose(odo.T_body_cam, seq.T_bc, atol=1e-9)
    # without the shift the frames sit 30 ms off their IMU (the first, at -30 ms, before it starts)
    t_no, P_no = run_sequence(model_dir, shifted, threads=1, quiet=True).trajectory
    np.testing.assert_allclose(t_no, t_ref[1:] - 0.03, atol=1e-6)
    # the camchain's stereo pair serves --depth stereo too
    assert euroc_rig(ref_dir).right is not None
    odo = run_sequence(model_dir, shifted, threads=1, quiet=True, camchain=chain, depth="stereo")
    assert len(odo.trajectory[0]) == len(seq)


def test_readme_real_rig_example_runs(model_dir, tmp_path, monkeypatch):
    """The README's 'A real rig' snippet, on a synthetic stereo rig described by a Kalibr camchain."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("**A real rig**"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    seq = make_sequence("car", seconds=0.8, height=64, width=128, seed=9, stereo_baseline_m=0.5)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "camchain-imucam.yaml").write_text(_camchain_for(seq, 0.0))
    results = []

    def rig_stream():
        for i, block in enumerate(_imu_blocks(seq)):
            yield seq.load_rgb(i)[..., 1], seq.load_right_rgb(i)[..., 1], block, float(seq.times_s[i])

    env = {"MODEL_DIR": model_dir, "rig_stream": rig_stream}
    exec(compile(code + "\n    results.append(result)\n", "README.md", "exec"), {**env, "results": results})
    assert len(results) == len(seq) and all(np.all(np.isfinite(r.pose)) for r in results)


def test_stereo_and_camchain_run_torch_free(model_dir, tmp_path):
    """--depth stereo --camchain in a process where torch and the training code cannot be imported
    gives the same trajectory as in this process."""
    import subprocess
    import sys

    from test_runtime_torchfree import CHILD

    seq = make_sequence("car", seconds=0.8, height=64, width=128, seed=12, stereo_baseline_m=0.5)
    seq_dir = _write(seq, tmp_path / "st", drop=("depth0",))
    chain = tmp_path / "camchain-imucam.yaml"
    chain.write_text(_camchain_for(seq, 0.0))
    out = tmp_path / "traj.txt"
    args = [str(model_dir), str(seq_dir), "--out", str(out), "--quiet", "--threads", "1", "--depth", "stereo",
            "--camchain", str(chain)]
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, cwd=tmp_path,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "LEAKED []" in proc.stdout
    ref = run_sequence(model_dir, seq_dir, threads=1, quiet=True, depth="stereo", camchain=chain).trajectory[1]
    np.testing.assert_allclose(read_tum(out).T_world_cam, ref, atol=1e-6)


def test_relative_depth_is_scaled_to_the_training_distribution(model_dir, train_seq):
    """The issue's mismatch: a relative-depth network's output reached the network at ~6x the
    training inputs' median (p99 policy).  With the manifest's training median it arrives there."""
    from dbvio_runtime.depth import depth_network_output_to_input, get_preset
    from dbvio_runtime.manifest import Manifest
    from dbvio_runtime.preprocess import preprocess_depth

    norm = Manifest.load(model_dir).depth_normalisation
    cfg_norm = DepthNormalisation(0.7, 60.0)
    assert norm == cfg_norm  # the statistic does not change the formula
    expect = float(np.median(np.concatenate([
        (lambda d: d[d > 0])(preprocess_depth(train_seq.load_depth(i), H, W, cfg_norm))
        for i in np.linspace(0, len(train_seq) - 1, min(24, len(train_seq))).round().astype(int)])))
    assert norm.train_median_input == pytest.approx(expect, rel=1e-6)
    # a perfect relative network: disparity proportional to 1/depth, at an arbitrary scale
    gt = train_seq.load_depth(3)
    disp = np.where(gt > 0, 37.0 / np.maximum(gt, 1e-3), 0.0).astype(np.float32)
    preset = get_preset("depth_anything_v2", keep_aspect=False)  # the output on the frame's own grid
    scaled = depth_network_output_to_input(disp[None, None], preset, H, W, norm)
    old = depth_network_output_to_input(disp[None, None], preset, H, W, cfg_norm)  # no statistic: p99
    truth = preprocess_depth(gt, H, W, cfg_norm)
    med = lambda a: float(np.median(a[a > 0]))  # noqa: E731
    assert med(scaled) == pytest.approx(norm.train_median_input, rel=0.1)
    assert abs(med(scaled) / med(truth) - 1) < 0.35 < med(old) / med(truth) - 1


def test_camera_remap_benchmark_runs(model_dir, tmp_path):
    """benchmarks/camera_remap.py on a tiny model and a short drive: the three runs give finite
    scores, and the real camera's frames written to disk are what its remap expects."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.camera_remap import real_camera, run
    from dbvio_runtime.euroc_reader import EurocSequence
    from dbvio_runtime.manifest import Manifest

    res = run(model_dir, [1001], seconds=3.0, lengths=(5.0, 10.0), work=tmp_path, threads=1)
    for label in ("training_camera", "real_remapped", "real_resized"):
        assert np.isfinite(res["mean"][label]["ate_rmse_m"])
    real = real_camera(Manifest.load(model_dir).camera)
    rig = euroc_rig(tmp_path / "car_s1001_real_camera")
    assert rig.camera == real and rig.camera.distortion == "radtan"
    frame = EurocSequence.open(tmp_path / "car_s1001_real_camera").load_rgb(0)
    assert frame.shape[:2] == real.size_hw and frame.std() > 10
    # the remapped real frame resembles the training camera's frame (same view), the resized one less so
    train_frame = EurocSequence.open(tmp_path / "car_s1001_train_camera").load_rgb(0).astype(np.float32)
    remapped = CameraRemap(real, Manifest.load(model_dir).camera).frame(frame)
    import cv2

    small = cv2.resize(remapped, (W * 2, H * 2), interpolation=cv2.INTER_AREA)
    small = cv2.resize(small, (train_frame.shape[1], train_frame.shape[0]), interpolation=cv2.INTER_AREA)
    resized = cv2.resize(frame, (train_frame.shape[1], train_frame.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.abs(small - train_frame).mean() < 0.6 * np.abs(resized.astype(np.float32) - train_frame).mean()


def test_depth_presets_keep_the_aspect_ratio():
    """A 2:1 frame goes into Depth Anything's 1:1 input letterboxed (one scale, centred, mean-colour
    padding) and the padding is cropped from the output; Metric3D's focal is the one the net saw."""
    from dbvio_runtime.depth import depth_network_input, depth_network_output_to_input, get_preset, letterbox
    from dbvio_runtime.preprocess import preprocess_depth

    da = get_preset("depth_anything_v2")
    frame = np.zeros((100, 200, 3), np.uint8)
    frame[:, :100] = 255  # left half white: a stretch would keep it in the left half too, but at 2.59x height
    assert letterbox(frame.shape[:2], da) == (259, 518, 129, 0, 2.59)
    x = depth_network_input(frame, da)
    assert x.shape == (1, 3, 518, 518)
    np.testing.assert_array_equal(x[0, :, :129], 0.0)  # padding: the mean colour
    np.testing.assert_array_equal(x[0, :, 129 + 259:], 0.0)
    white = (1.0 - np.array(IMAGENET_MEAN_)) / np.array(da.std)
    np.testing.assert_allclose(x[0, :, 200, 10], white, rtol=1e-6)
    # a network output at half the input size: the padded rows are cropped before resizing
    out = np.full((259, 259), 0.0, np.float32)
    out[64:64 + 130] = 4.0  # the content rows; padding rows hold 0 ("invalid")
    got = depth_network_output_to_input(out[None, None], da, 16, 32, DepthNormalisation(), frame.shape[:2])
    assert got.shape == (1, 16, 32) and np.all(got > 0)  # no padding leaked into the input
    with pytest.raises(InputError, match="frame_hw"):
        depth_network_output_to_input(out[None, None], da, 16, 32, DepthNormalisation())
    m3 = get_preset("metric3d", focal_px=400.0)
    h, w, top, left, s = letterbox((100, 200), m3)
    raw = np.full((616, 1064), 10.0, np.float32)
    d = depth_network_output_to_input(raw, m3, 16, 32, DepthNormalisation(), (100, 200))
    np.testing.assert_allclose(d, preprocess_depth(np.full((16, 32), 10.0 * 400.0 * s / 1000.0, np.float32), 16, 32,
                                                   DepthNormalisation()), rtol=1e-6)


IMAGENET_MEAN_ = (0.485, 0.456, 0.406)


@pytest.mark.filterwarnings("ignore:You are using the legacy TorchScript-based ONNX export")
def test_dbvio_run_onnx_depth_with_focal_length(model_dir, tmp_path):
    """--depth onnx:PATH:metric3d: --focal-px reaches the preset; without it the focal length of the
    frames the network gets (the remapped camera's) is used."""
    from test_runtime_depth import TinyDepthNet

    torch.manual_seed(0)
    path = tmp_path / "metric.onnx"
    with torch_threads(1):
        torch.onnx.export(TinyDepthNet().eval(), (torch.randn(1, 3, 616, 1064),), str(path), dynamo=False,
                          input_names=["image"], output_names=["depth"], opset_version=18)
    seq = make_sequence("car", seconds=0.5, height=64, width=128, seed=3)
    d = _write(seq, tmp_path / "mono", drop=("depth0",))
    odo = run_sequence(model_dir, d, threads=1, quiet=True, depth=f"onnx:{path}:metric3d", focal_px=500.0)
    assert odo.depth_source.preset.name == "metric3d" and odo.depth_source.preset.focal_px == 500.0
    assert len(odo.trajectory[0]) == len(seq)
    odo = run_sequence(model_dir, d, threads=1, quiet=True, depth=f"onnx:{path}:metric3d")
    assert odo.depth_source.preset.focal_px == pytest.approx(odo.rig.remap.output.fx)
    assert run_main([str(model_dir), str(d), "--out", str(tmp_path / "t.txt"), "--quiet", "--depth",
                     f"onnx:{path}:metric3d", "--focal-px", "321"]) == 0


@pytest.mark.filterwarnings("ignore::UserWarning")  # the fixture's OXTS faults (gap, dropped record) are reported
def test_dbvio_run_reads_the_kitti_odometry_layout(model_dir, tmp_path, kitti00):
    """dbvio-run on sequences/XX (+ raw OXTS) gives the trajectory of the same data read by the
    training loader and run from a EuRoC folder: one reader for both."""
    from dbvio_runtime.kitti_reader import KittiSequence
    from dbvio_train.data.kitti import load_kitti
    from test_data_kitti import write_fixture

    write_fixture(tmp_path, *kitti00)
    seq_dir = tmp_path / "dataset" / "sequences" / "00"
    (seq_dir / "depth_2").mkdir()
    for i, f in enumerate(sorted((seq_dir / "image_2").glob("*.png"))):
        np.save(seq_dir / "depth_2" / f"{f.stem}.npy", np.full((8, 26), 4.0 + 0.5 * i, np.float32))
    train_side = load_kitti(tmp_path / "dataset", "00", raw_root=tmp_path / "raw")
    euroc = write_euroc(train_side, tmp_path / "as_euroc")
    ref = run_sequence(model_dir, euroc, threads=1, quiet=True).trajectory
    odo = run_sequence(model_dir, seq_dir, threads=1, quiet=True, kitti_raw=tmp_path / "raw")
    got = odo.trajectory
    np.testing.assert_allclose(got[0], ref[0], atol=1e-6)
    np.testing.assert_allclose(got[1], ref[1], atol=1e-6)
    np.testing.assert_allclose(odo.R_bc, train_side.T_bc[:3, :3], atol=1e-12)
    assert odo.camera == KittiSequence(seq_dir, tmp_path / "raw").rig.camera  # P2, remapped
    # the CLI finds the layout by itself
    out = tmp_path / "k.txt"
    assert run_main([str(model_dir), str(seq_dir), "--kitti-raw", str(tmp_path / "raw"), "--out", str(out),
                     "--quiet", "--threads", "1"]) == 0
    np.testing.assert_allclose(read_tum(out).T_world_cam, got[1], atol=1e-6)


def test_odometer_refuses_a_camera_faster_than_the_training_rate(model_dir, train_seq):
    blocks = list(_imu_blocks(train_seq))
    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1))
    odo.step(train_seq.load_rgb(0), blocks[0], timestamp=0.0, depth=train_seq.load_depth(0))
    before = odo.state()
    half = train_seq.imu[(train_seq.imu[:, 0] > train_seq.imu[len(blocks[0]) - 1, 0]) & (train_seq.imu[:, 0] <= 0.05)]
    with pytest.raises(FrameRateError, match="every n-th frame"):  # 20 Hz frames into a 10 Hz model
        odo.step(train_seq.load_rgb(1), half, timestamp=0.05, depth=train_seq.load_depth(1))
    assert odo.state().index == before.index  # refused: nothing changed
    # skipping that frame and passing its IMU on is the fix: the next frame at 0.1 s is accepted
    rest = train_seq.imu[(train_seq.imu[:, 0] > 0.05) & (train_seq.imu[:, 0] <= train_seq.imu[len(blocks[0]) + len(blocks[1]) - 1, 0])]
    r = odo.step(train_seq.load_rgb(1), np.concatenate([half, rest]), timestamp=0.1, depth=train_seq.load_depth(1))
    assert r.index == 1
    loose = Odometer.from_dir(model_dir, options=OdometerOptions(threads=1, min_interval_fraction=None))
    loose.step(train_seq.load_rgb(0), blocks[0], timestamp=0.0, depth=train_seq.load_depth(0))
    assert loose.step(train_seq.load_rgb(1), half, timestamp=0.05, depth=train_seq.load_depth(1)).index == 1
    with pytest.raises(InputError, match="min_interval_fraction"):
        OdometerOptions(min_interval_fraction=1.5)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_dbvio_run_kitti_stereo_from_image_3(model_dir, tmp_path, kitti00):
    """KITTI's image_3 with P3 is the stereo partner: without depth_2 the default depth is stereo."""
    import shutil

    from dbvio_runtime.kitti_reader import KittiSequence
    from test_data_kitti import P2, write_fixture

    write_fixture(tmp_path, *kitti00)
    seq_dir = tmp_path / "dataset" / "sequences" / "00"
    shutil.copytree(seq_dir / "image_2", seq_dir / "image_3")
    P3 = P2.copy()
    P3[0, 3] = -P2[0, 0] * 0.54 + P2[0, 3]  # 0.54 m to the right of camera 2
    lines = (seq_dir / "calib.txt").read_text().splitlines()
    lines = [ln if not ln.startswith("P3:") else "P3: " + " ".join(f"{v:.12e}" for v in P3.ravel()) for ln in lines]
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n")
    k = KittiSequence(seq_dir, tmp_path / "raw")
    assert k.rig.T_right_left[0, 3] == pytest.approx(-0.54, abs=1e-6) and k.depth_files is None
    odo = run_sequence(model_dir, seq_dir, threads=1, quiet=True, kitti_raw=tmp_path / "raw")
    assert len(odo.trajectory[0]) == len(k)
