"""dbvio-metrics / dbvio-motion run in-process on files in tmp_path; JSON parsed; plots and tables."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dbvio_runtime.geometry import se3_from_rt, so3_exp
from dbvio_runtime.trajectory_io import read_euroc_groundtruth, read_kitti, write_kitti, write_times, write_tum
from dbvio_train.eval.ate_rpe import absolute_trajectory_error, relative_pose_error
from dbvio_train.eval.cli import metrics_main, motion_main
from dbvio_train.eval.kitti_metric import EUROC_LENGTHS_M, kitti_metric
from dbvio_train.eval.motion import motion_dynamics
from dbvio_train.eval.plots import (
    plot_error_vs_length,
    plot_motion_dynamics,
    plot_rpe_per_axis,
    plot_trajectories_top_view,
    top_view_axes,
)
from dbvio_train.eval.tables import SequenceScores, results_table_markdown, scores_from_metric
from conftest import SHARED_DATA

DATA = SHARED_DATA  # ../shared/data beside the repo (tests/conftest.py)
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is absent")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def kitti_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("kitti")
    gt = read_kitti(DATA / "KITTI_00_gt.txt").T_world_cam
    est = gt.copy()
    est[:, :3, 3] = gt[0, :3, 3] + 1.02 * (gt[:, :3, 3] - gt[0, :3, 3])
    write_kitti(d / "est.txt", est)
    return DATA / "KITTI_00_gt.txt", d / "est.txt", gt, est


def _json(capsys, argv, main=metrics_main):
    assert main(argv) == 0
    out = capsys.readouterr()
    return json.loads(out.out), out.err


def test_kitti_json(capsys, kitti_pair, tmp_path):
    gt_path, est_path, gt, est = kitti_pair
    obj, err = _json(capsys, ["kitti", str(gt_path), str(est_path), "--json", "--plot", str(tmp_path / "len.png")])
    ref = kitti_metric(gt, est)
    assert obj["t_rel_pct"] == pytest.approx(ref.t_rel_pct, rel=1e-9)
    assert obj["r_rel_deg_per_100m"] == pytest.approx(ref.r_rel_deg_per_100m, abs=1e-9)
    assert obj["r_rel_deg_per_km"] == pytest.approx(ref.r_rel_deg_per_km, abs=1e-8)
    assert obj["num_segments"] == ref.num_segments == sum(p["num_segments"] for p in obj["per_length"])
    assert [p["length_m"] for p in obj["per_length"]] == [100.0 * k for k in range(1, 9)]
    assert obj["association"] == "index" and "alignment: none" in err
    assert (tmp_path / "len.png").read_bytes()[:8] == PNG_MAGIC
    obj, _ = _json(capsys, ["kitti", str(gt_path), str(est_path), "--json", "--euroc-lengths"])
    assert obj["lengths_m"] == list(EUROC_LENGTHS_M)


def test_kitti_text_output(capsys, kitti_pair):
    gt_path, est_path, _, _ = kitti_pair
    assert metrics_main(["kitti", str(gt_path), str(est_path)]) == 0
    out = capsys.readouterr().out
    assert "alignment: none" in out and "t_rel" in out and "deg/100m" in out


def test_ate_and_rpe_on_tum_vs_euroc(capsys, tmp_path):
    gt = read_euroc_groundtruth(DATA / "V102_groundtruth.csv")
    rng = np.random.default_rng(4)
    keep = np.arange(0, len(gt.times_s), 10)
    T_est = gt.T_world_cam[keep] @ se3_from_rt(so3_exp(rng.normal(0, 0.01, (keep.size, 3))), rng.normal(0, 0.05, (keep.size, 3)))
    T_est[:, :3, 3] *= 0.9
    write_tum(tmp_path / "est.tum", gt.times_s[keep] + 0.002, T_est)
    G, E = gt.T_world_cam[keep], T_est

    obj, err = _json(capsys, ["ate", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "est.tum"), "--align", "sim3", "--json"])
    ref = absolute_trajectory_error(G, E, "sim3")
    assert obj["ate_rmse_m"] == pytest.approx(ref.rmse_m, abs=1e-6)
    assert obj["scale"] == pytest.approx(ref.scale, rel=1e-6) and obj["scale"] == pytest.approx(1 / 0.9, rel=0.01)
    assert obj["alignment"] == "sim3" and "alignment: sim3" in err
    assert obj["association"] == "timestamps" and obj["num_matched"] == keep.size

    obj, _ = _json(capsys, ["ate", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "est.tum"), "--json"])
    assert obj["alignment"] == "none" and "scale" not in obj
    assert obj["ate_rmse_m"] == pytest.approx(absolute_trajectory_error(G, E).rmse_m, abs=1e-6)

    obj, err = _json(capsys, ["rpe", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "est.tum"), "--delta-m", "5", "--json"])
    ref = relative_pose_error(G, E, 5.0, "m")
    assert obj["rpe_trans_mean_m"] == pytest.approx(ref.trans_stats_m.mean, abs=1e-6)
    assert obj["rpe_rot_mean_deg"] == pytest.approx(ref.rot_stats_deg.mean, abs=1e-6)
    assert obj["num_pairs"] == ref.pairs.shape[0] > 5 and obj["delta_unit"] == "m"
    obj, _ = _json(capsys, ["rpe", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "est.tum"), "--json"])
    assert obj["delta_unit"] == "frames" and obj["num_pairs"] == keep.size - 1


def test_kitti_files_with_times_are_associated(capsys, tmp_path, kitti_pair):
    _, est_path, gt, est = kitti_pair
    times = np.arange(gt.shape[0]) * 0.1
    write_times(tmp_path / "t.txt", times)
    write_tum(tmp_path / "est.tum", times[100:], est[100:])
    obj, _ = _json(capsys, ["ate", str(DATA / "KITTI_00_gt.txt"), str(tmp_path / "est.tum"), "--gt-times", str(tmp_path / "t.txt"), "--json"])
    assert obj["association"] == "timestamps" and obj["num_matched"] == gt.shape[0] - 100
    assert obj["ate_rmse_m"] == pytest.approx(absolute_trajectory_error(gt[100:], est[100:]).rmse_m, abs=1e-6)


def test_cli_errors_are_clear(capsys, tmp_path, kitti_pair):
    gt_path, _, gt, _ = kitti_pair
    write_kitti(tmp_path / "short.txt", gt[:10])
    assert metrics_main(["ate", str(gt_path), str(tmp_path / "short.txt")]) == 2
    assert "matched by index" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert metrics_main(["kitti", str(gt_path), str(tmp_path / "bad.txt")]) == 2
    assert "bad.txt:1" in capsys.readouterr().err
    assert motion_main([str(gt_path)]) == 2
    assert "--times" in capsys.readouterr().err


def test_motion_cli(capsys, tmp_path):
    argv = [str(DATA / "KITTI_00_gt.txt"), "--times", str(DATA / "KITTI_00_gt_times.txt"), "--json", "--plot", str(tmp_path / "m.png")]
    obj, _ = _json(capsys, argv, motion_main)
    for key in ("rot_energy_below_0p5hz", "trans_energy_below_0p5hz", "rot_acf_lag_s", "trans_acf_lag_s"):
        assert isinstance(obj[key], float)
    assert obj["rot_acf_lag_s"] < obj["trans_acf_lag_s"]
    assert (tmp_path / "m.png").read_bytes()[:8] == PNG_MAGIC
    obj, _ = _json(capsys, [str(DATA / "KITTI_00_gt.txt"), "--rate-hz", "10", "--window-s", "2", "--json"], motion_main)
    assert obj["trans_acf_lag_s"] is None and obj["trans_acf_above_threshold_in_window"] is True
    assert motion_main([str(DATA / "V102_groundtruth.csv"), "--rate-hz", "20"]) == 0
    text = capsys.readouterr().out
    assert "20.000 Hz" in text and "energy below 0.5 Hz" in text and "ACF < 0.5 after" in text


def test_plots_and_table(tmp_path, kitti_pair):
    _, _, gt, est = kitti_pair
    assert top_view_axes(gt) == (0, 2)  # KITTI: x-z plane (y is down)
    euroc = read_euroc_groundtruth(DATA / "V102_groundtruth.csv")
    assert top_view_axes(euroc.T_world_cam) == (0, 1)  # z-up world
    p = plot_trajectories_top_view(tmp_path / "top.png", gt, {"x1.02": est, "shifted": est + 0.0})
    res = kitti_metric(gt, est)
    q = plot_error_vs_length(tmp_path / "len.png", {"a": res})
    n = 50
    r = plot_rpe_per_axis(tmp_path / "rpe.png", np.arange(n) * 0.1, np.zeros((n, 3)), np.ones((n, 3)))
    m = plot_motion_dynamics(tmp_path / "motion.png", {"V102": motion_dynamics(euroc.times_s, euroc.T_world_cam, rate_hz=20)})
    for f in (p, q, r, m):
        assert f.read_bytes()[:8] == PNG_MAGIC and f.stat().st_size > 5000

    table = results_table_markdown(
        {"ours": {"05": scores_from_metric(res, 1.5), "07": SequenceScores(2.0, 10.0, 2.5)},
         "other": {"05": SequenceScores(3.0, 20.0, None)}},
        sequences=["05", "07"],
    )
    lines = table.strip().splitlines()
    assert lines[0].startswith("| Method | 05 t_rel (%) | 05 r_rel (°/km) | 05 ATE (m) | 07 t_rel (%)")
    assert "Ave. ATE (m)" in lines[0] and len(lines) == 4
    ours = [c.strip() for c in lines[2].strip("|").split("|")]
    assert ours[1] == f"{res.t_rel_pct:.2f}" and ours[7] == f"{(res.t_rel_pct + 2.0) / 2:.2f}"
    other = [c.strip() for c in lines[3].strip("|").split("|")]
    assert other[4] == "–" and other[7] == "–"  # missing sequence: no average


def test_repeated_timestamps_keep_the_first_pose_as_evo_does(capsys, tmp_path):
    """SLAM keyframe trajectories repeat timestamps: dbvio-metrics warns, keeps the first pose, counts the drops."""
    import warnings

    from dbvio_runtime.errors import DataFormatError
    from dbvio_runtime.trajectory_io import RepeatedTimestampsWarning, read_tum

    gt = read_euroc_groundtruth(DATA / "V102_groundtruth.csv")
    keep = np.arange(0, len(gt.times_s), 20)
    times, T = gt.times_s[keep], gt.T_world_cam[keep].copy()
    write_tum(tmp_path / "clean.tum", times, T)
    lines = (tmp_path / "clean.tum").read_text().splitlines()
    # repeat rows 5 and 9 with the same timestamp and a wrong pose (the first must win)
    bad = []
    for i, ln in enumerate(lines):
        bad.append(ln)
        if i in (5, 9):
            f = ln.split()
            bad.append(" ".join([f[0], "99", "99", "99", *f[4:]]))
    (tmp_path / "repeated.tum").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataFormatError, match="increase strictly"):
        read_tum(tmp_path / "repeated.tum")  # strict by default (the runtime's own files never repeat)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lenient = read_tum(tmp_path / "repeated.tum", repeated="keep_first")
    assert [w.message.dropped for w in caught if isinstance(w.message, RepeatedTimestampsWarning)] == [2]
    strict = read_tum(tmp_path / "clean.tum")
    np.testing.assert_array_equal(lenient.times_s, strict.times_s)
    np.testing.assert_allclose(lenient.T_world_cam, strict.T_world_cam, atol=1e-9)

    obj, err = _json(capsys, ["ate", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "repeated.tum"), "--json"])
    ref, _ = _json(capsys, ["ate", str(DATA / "V102_groundtruth.csv"), str(tmp_path / "clean.tum"), "--json"])
    assert obj["repeated_timestamps_dropped"] == {"est": 2} and "repeat the previous timestamp" in err
    assert obj["ate_rmse_m"] == pytest.approx(ref["ate_rmse_m"], abs=1e-9) and obj["num_matched"] == keep.size
