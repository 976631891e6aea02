"""Trajectory files: round trips, the real data files, evo agreement, and clear errors."""

from __future__ import annotations


import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbvio_runtime.errors import DataFormatError, InputError
from dbvio_runtime.geometry import se3_from_rt, so3_exp
from dbvio_runtime.trajectory_io import (
    TrajectoryFormat,
    detect_format,
    read_euroc_groundtruth,
    read_kitti,
    read_trajectory,
    read_tum,
    write_kitti,
    write_times,
    write_tum,
)
from conftest import SHARED_DATA

DATA = SHARED_DATA  # ../shared/data beside the repo (tests/conftest.py)
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is absent")


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return se3_from_rt(so3_exp(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 50.0, (n, 3)))


@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 20), seed=st.integers(0, 10_000))
def test_tum_round_trip(tmp_path_factory, n, seed):
    path = tmp_path_factory.mktemp("tum") / "traj.txt"
    T = _random_poses(n, seed)
    t = 1.4e9 + np.cumsum(np.random.default_rng(seed).uniform(0.01, 0.2, n))
    write_tum(path, t, T)
    data = read_tum(path)
    np.testing.assert_allclose(data.times_s, t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data.T_world_cam, T, rtol=0, atol=1e-12)


def test_tum_quaternion_is_xyzw_in_the_file(tmp_path):
    # 90 deg about z: wxyz (c, 0, 0, s) -> file order qx qy qz qw = 0 0 s c
    T = se3_from_rt(so3_exp(np.array([[0.0, 0.0, np.pi / 2]])), np.array([[1.0, 2.0, 3.0]]))
    write_tum(tmp_path / "a.txt", [0.5], T)
    row = [ln for ln in (tmp_path / "a.txt").read_text().splitlines() if not ln.startswith("#")][0]
    vals = np.array(row.split(), dtype=float)
    np.testing.assert_allclose(vals, [0.5, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_kitti_round_trip_and_times(tmp_path):
    T = _random_poses(7)
    write_kitti(tmp_path / "p.txt", T)
    write_times(tmp_path / "t.txt", np.arange(7) * 0.1)
    assert detect_format(tmp_path / "p.txt") is TrajectoryFormat.KITTI
    data = read_trajectory(tmp_path / "p.txt", times_path=tmp_path / "t.txt")
    np.testing.assert_array_equal(data.T_world_cam, T)  # %.17g is exact
    np.testing.assert_allclose(data.times_s, np.arange(7) * 0.1, atol=1e-12)
    assert read_kitti(tmp_path / "p.txt").times_s is None


@needs_data
def test_real_files_agree_with_evo():
    file_interface = pytest.importorskip("evo.tools.file_interface")
    kitti = read_trajectory(DATA / "KITTI_00_gt.txt")
    assert kitti.T_world_cam.shape == (4541, 4, 4)
    np.testing.assert_array_equal(kitti.T_world_cam, np.array(file_interface.read_kitti_poses_file(str(DATA / "KITTI_00_gt.txt")).poses_se3))
    path_m = np.sum(np.linalg.norm(np.diff(kitti.T_world_cam[:, :3, 3], axis=0), axis=1))
    assert path_m == pytest.approx(3724, abs=1.0)  # README reference figure

    euroc = read_trajectory(DATA / "V102_groundtruth.csv")
    assert detect_format(DATA / "V102_groundtruth.csv") is TrajectoryFormat.EUROC
    ref = file_interface.read_euroc_csv_trajectory(str(DATA / "V102_groundtruth.csv"))
    np.testing.assert_allclose(euroc.times_s, ref.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(euroc.T_world_cam, np.array(ref.poses_se3), rtol=0, atol=1e-12)
    assert euroc.times_s[-1] - euroc.times_s[0] == pytest.approx(83.5, abs=0.1)


@needs_data
def test_written_tum_is_readable_by_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    src = read_euroc_groundtruth(DATA / "V102_groundtruth.csv")
    write_tum(tmp_path / "v102.tum", src.times_s[:500], src.T_world_cam[:500])
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "v102.tum"))
    np.testing.assert_allclose(np.array(ref.poses_se3), src.T_world_cam[:500], atol=1e-12)
    np.testing.assert_allclose(ref.timestamps, src.times_s[:500], atol=1e-6)


@pytest.mark.parametrize(
    "name, text, line, fragment",
    [
        ("bad.tum", "# c\n0 1 2 3 0 0 0 1\n1 1 2 x 0 0 0 1\n", 3, "non-numeric"),
        ("short.tum", "0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n", 2, "TUM row: expected 8 fields, got 7"),
        ("quat.tum", "0 1 2 3 0 0 0 2\n", 1, "quaternion norm"),
        ("order.tum", "1 1 2 3 0 0 0 1\n0.5 1 2 3 0 0 0 1\n", 2, "increase strictly"),
        ("nan.tum", "0 1 2 nan 0 0 0 1\n", 1, "non-finite"),
    ],
)
def test_malformed_tum_rows_name_file_and_line(tmp_path, name, text, line, fragment):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(DataFormatError, match=fragment) as info:
        read_tum(path)
    assert info.value.line == line and info.value.path == path
    assert f"{path}:{line}" in str(info.value)


def test_malformed_kitti_and_euroc(tmp_path):
    (tmp_path / "k.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match="KITTI row: expected 12 fields, got 11") as info:
        read_kitti(tmp_path / "k.txt")
    assert info.value.line == 2
    (tmp_path / "e.csv").write_text("#timestamp,x\n1.5,0,0,0,1,0,0,0\n")
    with pytest.raises(DataFormatError, match="integer") as info:
        read_euroc_groundtruth(tmp_path / "e.csv")
    assert info.value.line == 2


def test_detection_and_misuse(tmp_path):
    (tmp_path / "five.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DataFormatError, match="expected 8"):
        detect_format(tmp_path / "five.txt")
    with pytest.raises(DataFormatError, match="not found"):
        read_trajectory(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# only a comment\n")
    with pytest.raises(DataFormatError, match="no data rows"):
        read_tum(tmp_path / "empty.txt")
    write_tum(tmp_path / "a.tum", [0.0], np.eye(4)[None])
    with pytest.raises(InputError, match="only meaningful for KITTI"):
        read_trajectory(tmp_path / "a.tum", times_path=tmp_path / "a.tum")
    with pytest.raises(InputError, match=r"\(N, 4, 4\)"):
        write_kitti(tmp_path / "b.txt", np.eye(4))
    write_kitti(tmp_path / "c.txt", _random_poses(3))
    write_times(tmp_path / "t.txt", [0.0, 0.1])
    with pytest.raises(DataFormatError, match="2 rows"):
        read_kitti(tmp_path / "c.txt", tmp_path / "t.txt")
