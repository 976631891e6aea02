"""Issue 20, a view: ``dbvio-run --rerun-save FILE.rrd`` (and ``--steps-out``) on a short synthetic run,
read back with rerun's own reader; skipped cleanly without the ``[viz]`` extra."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny model with uncertainty heads run by dbvio-run over a 2 s synthetic EuRoC sequence."""
    from dbvio_runtime.cli import main
    from dbvio_train.data.synthetic import make_sequence, write_euroc
    from runtime_streams import exported_tiny

    root = tmp_path_factory.mktemp("viz")
    _, model = exported_tiny(root, name="uncertainty", predict_uncertainty=True)
    seq = make_sequence("car", seconds=2.0, height=32, width=64, seed=5)
    write_euroc(seq, root / "seq")
    return main, root, model, seq


def test_steps_out_logs_every_frame(run):
    from dbvio_runtime.steplog import read_steps
    from dbvio_runtime.trajectory_io import read_tum

    main, root, model, seq = run
    assert main([str(model), str(root / "seq"), "--out", str(root / "t.tum"), "--steps-out", str(root / "s.csv"),
                 "--quiet"]) == 0
    steps = read_steps(root / "s.csv")
    traj = read_tum(root / "t.tum")
    n = len(seq.times_s)
    assert len(steps["t_s"]) == len(traj.times_s) == n
    np.testing.assert_allclose(steps["t_s"], traj.times_s, atol=1e-6)
    assert np.all(steps["var"][1:] > 0) and np.all(steps["var"][0] == 0)
    assert np.all(np.diff(steps["pose_var"][1:, 3:].sum(1)) > 0)  # the pose covariance grows
    assert np.all((steps["depth_coverage"] > 0) & (steps["depth_coverage"] <= 1))
    # the logged outputs are the trajectory's steps
    from dbvio_runtime.geometry import se3_relative, se3_to_rotvec_trans

    rel = se3_to_rotvec_trans(se3_relative(traj.T_world_cam[:-1], traj.T_world_cam[1:]))
    np.testing.assert_allclose(steps["outputs"][1:], rel, atol=1e-5)


def test_rerun_recording_is_written_and_reads_back(run):
    rr = pytest.importorskip("rerun", reason="the [viz] extra (rerun-sdk) is not installed")
    from rerun.chunk import RrdReader

    from dbvio_runtime.trajectory_io import read_tum

    main, root, model, seq = run
    rrd = root / "run.rrd"
    assert main([str(model), str(root / "seq"), "--out", str(root / "t2.tum"), "--rerun-save", str(rrd),
                 "--quiet"]) == 0
    assert rrd.stat().st_size > 1000
    store = RrdReader(rrd).stream().collect()
    paths = set(store.schema().entity_paths())
    want = {"/camera/image", "/camera/depth", "/world/estimate", "/world/camera", "/world/ground_truth",
            "/world/camera_uncertainty", "/uncertainty/sigma_rot_deg", "/uncertainty/sigma_trans_m", "/status",
            "/health/status_flags", "/health/depth_coverage"}
    assert want <= paths, want - paths
    cols: dict[str, dict[str, list]] = {}
    for ch in store.stream():
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            cols.setdefault(ch.entity_path, {}).setdefault(name, []).extend(rb.column(name).to_pylist())
    n = len(seq.times_s)
    assert len(cols["/camera/image"]["Image:buffer"]) == n
    assert sorted(cols["/status"]["frame"]) == list(range(n))
    assert set(t[0] for t in cols["/status"]["TextLog:text"]) <= {"OK", "FRAME_DROPPED"}
    # the last trajectory strip ends where the written trajectory does
    last = max(zip(cols["/world/estimate"]["frame"], cols["/world/estimate"]["LineStrips3D:strips"]))[1]
    T = read_tum(root / "t2.tum").T_world_cam
    np.testing.assert_allclose(np.array(last[0])[-1], T[-1, :3, 3], atol=1e-5)
    assert len(last[0]) == n
    # ground truth: one static strip, from the origin, as long as the sequence
    gt = cols["/world/ground_truth"]["LineStrips3D:strips"][0][0]
    np.testing.assert_allclose(gt[0], 0.0, atol=1e-6)
    assert len(gt) >= n
    halves = np.array([h[0] for h in cols["/world/camera_uncertainty"]["Ellipsoids3D:half_sizes"]])
    assert np.all(halves[1:] > 0)


def test_viewer_without_the_extra_fails_with_a_clear_error(run, monkeypatch):
    import sys

    from dbvio_runtime.viz import RerunLogger, VizUnavailableError

    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(VizUnavailableError, match=r"\[viz\]"):
        RerunLogger(save="x.rrd")
    main, root, model, _ = run
    assert main([str(model), str(root / "seq"), "--out", str(root / "t3.tum"), "--rerun-save",
                 str(root / "x.rrd"), "--quiet"]) == 2


def test_live_viewer_that_never_answers_is_reported_not_hung(run):
    pytest.importorskip("rerun", reason="the [viz] extra (rerun-sdk) is not installed")
    import time

    from dbvio_runtime.viz import RerunLogger, VizUnavailableError

    t0 = time.perf_counter()
    viz = RerunLogger(live=True, url="rerun+http://127.0.0.1:9/proxy", flush_timeout_s=1.0)
    viz.rec.log("x", viz._rr.Scalars(1.0))
    with pytest.raises(VizUnavailableError, match="no rerun viewer reachable"):
        viz.close()
    assert time.perf_counter() - t0 < 30
