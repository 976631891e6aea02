"""KITTI odometry + raw OXTS loader on tiny fixtures in the real layouts (real KITTI 00 GT rows), and its errors."""

from __future__ import annotations

import warnings
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest

from dbvio_runtime.errors import DataFormatError, InputError
from dbvio_runtime.geometry import se3_from_rt, se3_relative, se3_to_rotvec_trans, so3_exp
from dbvio_train.data.kitti import ODOMETRY_TO_RAW, load_kitti, parse_kitti_timestamp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
N_FRAMES = 12
T0_NS = parse_kitti_timestamp("2011-10-03 12:55:34.910497697", Path("x"), 1)  # raw clock of odometry frame 0
P2 = np.array([[718.856, 0.0, 607.1928, 45.38225], [0.0, 718.856, 185.2157, -0.1130887], [0.0, 0.0, 1.0, 0.003779761]])
# known extrinsics: IMU -> velodyne, velodyne -> cam0 (the usual axis swap plus small rotations), rectification
T_VELO_IMU = se3_from_rt(so3_exp([0.01, -0.02, 0.03]), [-0.81, 0.32, -0.80])
R_CAM_VELO_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM_VELO = se3_from_rt(so3_exp([0.004, 0.01, -0.006]) @ R_CAM_VELO_AXES, [-0.004, -0.076, -0.27])
R_RECT_00 = so3_exp([0.002, -0.003, 0.001])


def gyro_true(t):  # body rates (rad/s), linear in time so interpolation is exact
    return np.stack([0.01 + 0.02 * t, -0.03 + 0.01 * t, 0.2 - 0.05 * t], axis=-1)


def acc_true(t):  # body specific force (m/s^2), gravity on z
    return np.stack([0.3 + 0.1 * t, -0.2 + 0.05 * t, 9.81 - 0.02 * t], axis=-1)


def _stamp(ns: int) -> str:
    s, frac = divmod(int(ns), 1_000_000_000)
    return datetime.fromtimestamp(s, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S") + f".{frac:09d}"


def _rigid(path: Path, T: np.ndarray) -> None:
    path.write_text("calib_time: 25-May-2012 16:47:16\nR: " + " ".join(f"{v:.12e}" for v in T[:3, :3].ravel())
                    + "\nT: " + " ".join(f"{v:.12e}" for v in T[:3, 3]) + "\n")


def _oxts_line(t: float) -> str:
    v = np.zeros(30)
    v[0:6] = [49.0, 8.4, 116.0, 0.02, -0.01, 1.2]
    v[6:11] = [3.0, 4.0, 5.0, 0.1, 0.05]
    v[11:14] = acc_true(t)
    v[14:17] = [100.0, 200.0, 300.0]  # af al au (earth tangent): must NOT be used
    v[17:20] = gyro_true(t)
    v[20:23] = [7.0, 8.0, 9.0]  # wf wl wu: must NOT be used
    v[23:30] = [0.3, 0.05, 4, 10, 5, 5, 6]
    return " ".join(f"{x:.15g}" for x in v) + "\n"


def write_fixture(root: Path, gt_rows: list[str], gt_times: np.ndarray, seq_id: str = "00",
                  oxts_start_s: float = -0.35, oxts_end_s: float = 0.3) -> dict:
    """KITTI odometry + raw layouts; returns the OXTS record times (times.txt clock) actually written."""
    date, drive, start, _ = ODOMETRY_TO_RAW[seq_id]
    seq = root / "dataset" / "sequences" / seq_id
    (seq / "image_2").mkdir(parents=True)
    for i in range(N_FRAMES):
        img = np.zeros((8, 26, 3), np.uint8)
        img[..., 0], img[..., 2] = 10 * i, 200  # B and R differ: RGB order is checked
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), img)
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in gt_times))
    p = " ".join(f"{v:.12e}" for v in P2.ravel())
    (seq / "calib.txt").write_text(f"P0: {p}\nP1: {p}\nP2: {p}\nP3: {p}\nTr: {' '.join(['0'] * 12)}\n")
    (root / "dataset" / "poses").mkdir()
    (root / "dataset" / "poses" / f"{seq_id}.txt").write_text("".join(gt_rows))

    day = root / "raw" / date
    drive_dir = day / f"{date}_drive_{drive}_extract"
    sync_dir = day / f"{date}_drive_{drive}_sync"  # the camera clock: <drive>_sync/image_02/timestamps.txt
    (drive_dir / "oxts" / "data").mkdir(parents=True)
    (sync_dir / "image_02").mkdir(parents=True)
    _rigid(day / "calib_imu_to_velo.txt", T_VELO_IMU)
    _rigid(day / "calib_velo_to_cam.txt", T_CAM_VELO)
    (day / "calib_cam_to_cam.txt").write_text("calib_time: 09-Jan-2012 14:00:15\ncorner_dist: 9.950000e-02\n"
                                              "R_rect_00: " + " ".join(f"{v:.12e}" for v in R_RECT_00.ravel()) + "\n")
    # raw image clock: frames before `start` at ~10.36 Hz, then the odometry frames on times.txt
    pre = [T0_NS - int(round((start - j) * 0.1036e9)) for j in range(start)]
    img_ns = pre + [T0_NS + int(round(t * 1e9)) for t in gt_times]
    (sync_dir / "image_02" / "timestamps.txt").write_text("".join(_stamp(t) + "\n" for t in img_ns))

    # ~100 Hz OXTS with jitter, a 0.15 s gap, a dropped record (stamp, no file), a swapped pair, a duplicate
    rng = np.random.default_rng(5)
    t_rec = []
    t = oxts_start_s
    while t <= gt_times[-1] + oxts_end_s:
        t_rec.append(t)
        t += 0.01 + rng.uniform(-0.0015, 0.0015)
    t_rec = np.array(t_rec)
    gap_at = 40
    t_rec = np.r_[t_rec[:gap_at], t_rec[gap_at + 14 :]]  # ~0.15 s without records
    ns = [T0_NS + int(round(x * 1e9)) for x in t_rec]
    order = list(range(len(ns)))
    order[70], order[71] = order[71], order[70]  # out of time order (stamp and data travel together)
    order.insert(90, order[90])  # a duplicate record
    dropped = 55
    lines = []
    for i, j in enumerate(order):
        lines.append(_stamp(ns[j]) + "\n")
        if i != dropped:
            (drive_dir / "oxts" / "data" / f"{i:010d}.txt").write_text(_oxts_line((ns[j] - T0_NS) * 1e-9))
    (drive_dir / "oxts" / "timestamps.txt").write_text("".join(lines))
    return {"odometry": root / "dataset", "raw": root / "raw", "drive": drive_dir, "seq": seq, "day": day,
            "sync": sync_dir}


@pytest.fixture
def kitti00():
    gt, times = DATA / "KITTI_00_gt.txt", DATA / "KITTI_00_gt_times.txt"
    if not gt.is_file() or not times.is_file():
        pytest.skip("../shared/data/KITTI_00_gt.txt / KITTI_00_gt_times.txt absent")
    rows = gt.read_text().splitlines(keepends=True)[:N_FRAMES]
    t = np.array([float(x) for x in times.read_text().split()[:N_FRAMES]])
    return rows, t


def _load(paths, seq_id="00", **kw):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        seq = load_kitti(paths["odometry"], seq_id, raw_root=paths["raw"], **kw)
    return seq, [str(x.message) for x in w]


@pytest.mark.parametrize("seq_id", ["00", "08"])  # 08 starts at raw frame 1100
def test_load_kitti_fixture(tmp_path, kitti00, seq_id):
    rows, times = kitti00
    paths = write_fixture(tmp_path, rows, times, seq_id)
    seq, msgs = _load(paths, seq_id)
    assert len(seq) == N_FRAMES and seq.image_size == (8, 26)
    np.testing.assert_allclose(seq.times_s, times)
    rgb = seq.load_rgb(3)
    assert rgb.dtype == np.uint8 and rgb.shape == (8, 26, 3) and rgb[0, 0, 0] == 200 and rgb[0, 0, 2] == 30
    np.testing.assert_allclose(seq.K, P2[:, :3])
    # labels vs relative poses computed by hand from the real GT rows
    T = np.array([np.vstack([np.array(r.split(), float).reshape(3, 4), [0, 0, 0, 1]]) for r in rows])
    def rigid_inv(A):  # the rows are orthonormal to ~1e-7 only: the rigid inverse, as Sequence uses
        return np.vstack([np.c_[A[:3, :3].T, -A[:3, :3].T @ A[:3, 3]], [0, 0, 0, 1]])

    by_hand = [rigid_inv(T[i]) @ T[i + 1] for i in range(N_FRAMES - 1)]
    np.testing.assert_allclose(seq.relative_poses(), by_hand, atol=1e-12)
    np.testing.assert_allclose(seq.relative_pose_labels(), se3_to_rotvec_trans(se3_relative(T[:-1], T[1:])), atol=1e-12)
    # extrinsic from the raw calibration: IMU <- rectified cam0
    T_rect = np.eye(4)
    T_rect[:3, :3] = R_RECT_00
    np.testing.assert_allclose(seq.T_bc, np.linalg.inv(T_rect @ T_CAM_VELO @ T_VELO_IMU), atol=1e-12)
    np.testing.assert_allclose(seq.R_bc @ [0, 0, 1], [1, 0, 0], atol=0.05)  # camera forward = vehicle forward
    # IMU: uniform 100 Hz, body-frame fields (linear signals: exact through gap, drop, swap, duplicate)
    imu = seq.imu
    assert imu[0, 0] <= times[0] and imu[-1, 0] >= times[-1]
    np.testing.assert_allclose(np.diff(imu[:-1, 0]), 0.01, atol=1e-9)
    np.testing.assert_allclose(imu[:, 1:4], gyro_true(imu[:, 0]), atol=1e-9)
    np.testing.assert_allclose(imu[:, 4:7], acc_true(imu[:, 0]), atol=1e-9)
    assert np.all(np.abs(imu[:, 4:7]) < 20) and np.all(np.abs(imu[:, 1:4]) < 1)  # af/al/au, wf/wl/wu unused
    rep = seq.imu_report
    assert (rep.source, rep.clock) == ("extract", "image_02 (sync)")
    assert (rep.num_unsorted, rep.num_duplicates, rep.num_missing_files) == (1, 1, 1)
    assert len(rep.gaps) == 1 and 0.14 < rep.gaps[0][1] < 0.17
    assert any("gap" in m for m in msgs) and any("sorted" in m for m in msgs) and any("duplicate" in m for m in msgs)
    assert seq.raw_frames[0] == ODOMETRY_TO_RAW[seq_id][2]
    # windows: the runtime's rule on the resampled stream, AGE from gravity alignment
    w = seq.imu_windows(10)
    assert w.shape == (N_FRAMES - 1, 11, 7)
    np.testing.assert_allclose(w[:, :, 1:4], gyro_true(w[:, :, 0]), atol=1e-9)
    R0 = seq.initial_attitude
    np.testing.assert_allclose(R0.T @ [0, 0, 1], seq.R_bc.T @ acc_true(times[0]) / np.linalg.norm(acc_true(times[0])),
                               atol=0.05)  # the world z (up) seen in the camera is the measured specific force
    assert seq.age_phi(10).shape == (N_FRAMES - 1, 11, 3)


def test_missing_cam_to_cam_is_an_error_not_identity(tmp_path, kitti00):
    paths = write_fixture(tmp_path, *kitti00)
    (paths["day"] / "calib_cam_to_cam.txt").unlink()
    _expect(paths, "missing calib_cam_to_cam.txt", "calib_cam_to_cam.txt")


def test_camera_imu_clock_is_never_guessed(tmp_path, kitti00):
    """Without <drive>_sync/image_02/timestamps.txt: an error naming it, or the explicit offset."""
    rows, times = kitti00
    paths = write_fixture(tmp_path, rows, times)
    (paths["sync"] / "image_02" / "timestamps.txt").unlink()
    e = _expect(paths, "never guessed", "image_02")
    assert "_sync" in str(e.path) and "kitti_clock_offset_s" in str(e)
    # the explicit offset: frame 0 is 0.35 s after the first OXTS record (the fixture starts it at -0.35 s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = load_kitti(paths["odometry"], "00", raw_root=paths["raw"], clock_offset_s=0.35 + times[0])
    assert seq.imu_report.clock.startswith("offset +0.35")
    np.testing.assert_allclose(seq.imu[:, 1:4], gyro_true(seq.imu[:, 0]), atol=2e-6)
    from dbvio_runtime.kitti_reader import KittiSequence  # dbvio-run's reader: the same rule

    with pytest.raises(DataFormatError, match="never guessed"):
        KittiSequence(paths["seq"], paths["raw"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = KittiSequence(paths["seq"], paths["raw"], clock_offset_s=0.35 + times[0])
    np.testing.assert_allclose(run.imu, seq.imu)
    assert run.segments == [(0, N_FRAMES)]
    # the extract drive's own image timestamps do not count (its frame numbering is not the odometry's)
    (paths["drive"] / "image_02").mkdir()
    (paths["drive"] / "image_02" / "timestamps.txt").write_text(_stamp(T0_NS) + "\n")
    _expect(paths, "never guessed", "_sync")


def _sync_oxts(paths, times, jitter_ns):
    """Replace the drive by the 10 Hz synced OXTS: one record per frame, stamped ``jitter_ns`` off it."""
    d = paths["drive"]
    for f in (d / "oxts" / "data").iterdir():
        f.unlink()
    t_rec = [T0_NS + int(round(t * 1e9)) + j for t, j in zip(times, jitter_ns)]
    for i, ns in enumerate(t_rec):
        (d / "oxts" / "data" / f"{i:010d}.txt").write_text(_oxts_line((ns - T0_NS) * 1e-9))
    (d / "oxts" / "timestamps.txt").write_text("".join(_stamp(ns) + "\n" for ns in t_rec))
    (paths["sync"] / "oxts").mkdir()
    (d / "oxts").rename(paths["sync"] / "oxts")
    d.rmdir()


def test_sync_drive_accepted_within_its_jitter_with_a_warning(tmp_path, kitti00):
    rows, times = kitti00
    paths = write_fixture(tmp_path, rows, times)
    # real synced OXTS is stamped a few ms off its frame: here 4 ms after the first, 3 ms before the last
    jitter = np.zeros(len(times), np.int64)
    jitter[0], jitter[-1], jitter[5] = 4_000_000, -3_000_000, 2_000_000
    _sync_oxts(paths, times, jitter)
    seq, msgs = _load(paths)
    rep = seq.imu_report
    assert rep.source == "sync" and rep.clock == "image_02 (sync)" and rep.clean  # the 10 Hz spacing is no gap
    assert any("10 Hz" in m and "2 real records" in m and "_extract" in m for m in msgs)
    assert seq.imu[0, 0] <= times[0] and seq.imu[-1, 0] >= times[-1]
    np.testing.assert_allclose(seq.imu[5:-5, 1:4], gyro_true(seq.imu[5:-5, 0]), atol=1e-4)
    # beyond the jitter tolerance the stream does not cover the frames
    paths = write_fixture(tmp_path / "b", rows, times)
    jitter[0] = 60_000_000
    _sync_oxts(paths, times, jitter)
    _expect(paths, "does not cover the frames", "timestamps.txt")


def test_bad_arguments(tmp_path):
    with pytest.raises(InputError):
        load_kitti(tmp_path, "00", raw_root=tmp_path, imu_rate_hz=0.0)
    with pytest.raises(DataFormatError, match="no raw drive"):
        load_kitti(tmp_path, "11", raw_root=tmp_path)  # test sequences: no GT, no raw drive


def test_seq03_rejected(tmp_path):
    with pytest.raises(DataFormatError, match="03 has no IMU data"):
        load_kitti(tmp_path, "03", raw_root=tmp_path)
    with pytest.raises(DataFormatError, match="03 has no IMU data"):
        load_kitti(tmp_path, 3, raw_root=tmp_path)


def _expect(paths, match, path_part=None, line=None, seq_id="00"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DataFormatError, match=match) as e:
            load_kitti(paths["odometry"], seq_id, raw_root=paths["raw"])
    if path_part is not None:
        assert path_part in str(e.value.path)
    if line is not None:
        assert e.value.line == line
    return e.value


def test_missing_files(tmp_path, kitti00):
    paths = write_fixture(tmp_path, *kitti00)
    (paths["seq"] / "times.txt").unlink()
    _expect(paths, "missing times.txt", "times.txt")
    paths = write_fixture(tmp_path / "b", *kitti00)
    (paths["day"] / "calib_imu_to_velo.txt").unlink()
    _expect(paths, "missing calibration file", "calib_imu_to_velo.txt")
    paths = write_fixture(tmp_path / "c", *kitti00)
    (paths["drive"] / "oxts" / "timestamps.txt").rename(paths["drive"] / "x.txt")
    _expect(paths, "missing timestamps file", "oxts")
    paths = write_fixture(tmp_path / "d", *kitti00)
    paths["day"].rename(paths["day"].parent / "elsewhere")
    _expect(paths, "missing raw recording day", "2011_10_03")


def test_nan_rows_and_column_counts(tmp_path, kitti00):
    rows, times = kitti00
    bad = rows.copy()
    bad[4] = bad[4].replace(bad[4].split()[3], "nan", 1)
    paths = write_fixture(tmp_path, bad, times)
    _expect(paths, "NaN", "poses", line=5)
    paths = write_fixture(tmp_path / "b", rows, times)
    f = paths["drive"] / "oxts" / "data" / "0000000007.txt"
    f.write_text(" ".join(f.read_text().split()[:29]) + "\n")  # 29 of 30 fields: a truncated record, dropped
    seq, msgs = _load(paths)
    assert seq.imu_report.num_truncated == 1 and any("0000000007.txt" in d for d in seq.imu_report.dropped)
    assert any("truncated OXTS" in m for m in msgs)
    paths = write_fixture(tmp_path / "c", rows, times)
    f = paths["drive"] / "oxts" / "data" / "0000000009.txt"
    v = f.read_text().split()
    v[17] = "nan"
    f.write_text(" ".join(v) + "\n")
    _expect(paths, "NaN", "0000000009.txt", line=1)
    paths = write_fixture(tmp_path / "d", rows, times)
    (paths["seq"] / "calib.txt").write_text("P0: 1 2 3\n")
    _expect(paths, "no 'P2:' line", "calib.txt")


def test_unequal_lengths_times_and_coverage(tmp_path, kitti00):
    rows, times = kitti00
    paths = write_fixture(tmp_path, rows, times)
    (paths["seq"] / "image_2" / "000011.png").unlink()
    _expect(paths, "unequal lengths: 11 images")
    paths = write_fixture(tmp_path / "b", rows[:-1], times)
    _expect(paths, "11 poses")
    t = times.copy()
    t[6] = t[4]
    paths = write_fixture(tmp_path / "c", rows, t)
    _expect(paths, "not strictly increasing", "times.txt", line=7)
    paths = write_fixture(tmp_path / "d", rows, times, oxts_end_s=-0.3)  # OXTS stops before the last frame
    _expect(paths, "does not cover the frames", "timestamps.txt")
    paths = write_fixture(tmp_path / "e", rows, times)
    ts = paths["drive"] / "oxts" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    lines[3] = "2011-10-03 25:99:00.1"
    ts.write_text("\n".join(lines) + "\n")
    _expect(paths, "invalid timestamp|is not", "timestamps.txt", line=4)


def test_long_imu_gap_splits_the_drive_into_valid_segments(tmp_path, kitti00):
    from dbvio_train.data.sequence import split_segments

    rows, times = kitti00
    paths = write_fixture(tmp_path, rows, times)
    ts = paths["drive"] / "oxts" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    # drop every record in a 0.6 s hole in the middle of the frames (their data files go too)
    t = np.array([(parse_kitti_timestamp(l, ts, i + 1) - T0_NS) * 1e-9 for i, l in enumerate(lines)])
    hole = (t > times[4] + 0.01) & (t < times[4] + 0.61)
    data = paths["drive"] / "oxts" / "data"
    files = sorted(data.glob("*.txt"))
    keep = [i for i in range(len(lines)) if not hole[i]]
    texts = {i: (data / f"{i:010d}.txt").read_text() for i in keep if (data / f"{i:010d}.txt").is_file()}
    for f in files:
        f.unlink()
    for new, i in enumerate(keep):
        if i in texts:
            (data / f"{new:010d}.txt").write_text(texts[i])
    ts.write_text("\n".join(lines[i] for i in keep) + "\n")
    seq, msgs = _load(paths)
    hole_lo, hole_hi = times[4] + 0.01, times[4] + 0.61
    bad_pairs = [i for i in range(N_FRAMES - 1) if times[i + 1] > hole_lo and times[i] < hole_hi]
    assert bad_pairs  # the hole covers whole frame pairs
    assert seq.segments == [(0, bad_pairs[0] + 1), (bad_pairs[-1] + 1, N_FRAMES)]
    assert any("IMU gap" in d for d in seq.imu_report.dropped) and any("valid segment" in m for m in msgs)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        segs = split_segments(seq, min_frames=3)
    assert [len(s) for s in segs] == [b - a for a, b in seq.segments if b - a >= 3]
    assert any("keep" in str(x.message) for x in w)
    for s, (a, b) in zip(segs, [r for r in seq.segments if r[1] - r[0] >= 3]):
        np.testing.assert_allclose(s.times_s, times[a:b])
        np.testing.assert_allclose(s.relative_pose_labels(), seq.relative_pose_labels()[a:b - 1])
        assert s.imu[0, 0] <= s.times_s[0] and s.imu[-1, 0] >= s.times_s[-1]
        np.testing.assert_array_equal(s.load_rgb(0), seq.load_rgb(a))


def test_window_dataset_over_kitti(tmp_path, kitti00):
    torch = pytest.importorskip("torch")
    from dbvio_train.data.windows import VioWindowDataset

    seq, _ = _load(write_fixture(tmp_path, *kitti00))
    assert not seq.has_depth
    with pytest.raises(InputError, match="has no depth"):  # never train a DGF model on zeros
        VioWindowDataset([seq], seq_len=4, k=10, height=8, width=16)
    ds = VioWindowDataset([seq], seq_len=4, k=10, height=8, width=16, use_depth=False)
    assert len(ds) == (N_FRAMES - 4) // 3 + 1
    item = ds[1]
    assert item["rgb"].shape == (4, 3, 8, 16) and item["imu"].shape == (3, 11, 6)
    assert torch.all(item["depth"] == 0)
    np.testing.assert_allclose(item["imu"].numpy(), seq.imu_windows(10)[3:6, :, 1:7], atol=1e-5)
    np.testing.assert_allclose(item["rel_pose"].numpy(), seq.relative_pose_labels()[3:6], atol=1e-6)
    np.testing.assert_allclose(item["phi"].numpy(), seq.age_phi(10)[3:6], atol=1e-5)


def test_precomputed_depth_maps_are_loaded_per_frame(tmp_path, kitti00):
    paths = write_fixture(tmp_path, *kitti00)
    seq_dir = Path(paths["odometry"]) / "sequences" / "00"
    (seq_dir / "depth_2").mkdir()
    images = sorted((seq_dir / "image_2").glob("*.png"))
    for i, f in enumerate(images):
        if i % 2:  # one map per frame, in the frame's pixels (8 x 26)
            np.save(seq_dir / "depth_2" / f"{f.stem}.npy", np.full((8, 26), 1.0 + i, np.float32))
        else:  # 16-bit millimetres
            cv2.imwrite(str(seq_dir / "depth_2" / f"{f.stem}.png"), np.full((8, 26), 1000 * (1 + i), np.uint16))
    seq, _ = _load(paths)
    assert seq.has_depth
    for i in (0, 1, 5):
        np.testing.assert_allclose(seq.load_depth(i), 1.0 + i, rtol=1e-6)
    (seq_dir / "depth_2" / f"{images[3].stem}.npy").unlink()
    with pytest.raises(DataFormatError, match=images[3].name):
        _load(paths)


def test_depth_map_of_the_wrong_shape_names_the_file(tmp_path, kitti00):
    paths = write_fixture(tmp_path, *kitti00)
    seq_dir = Path(paths["odometry"]) / "sequences" / "00"
    (seq_dir / "depth_2").mkdir()
    for i, f in enumerate(sorted((seq_dir / "image_2").glob("*.png"))):
        np.save(seq_dir / "depth_2" / f"{f.stem}.npy", np.full((8, 16) if i == 2 else (8, 26), 3.0, np.float32))
    seq, _ = _load(paths)
    assert seq.load_depth(1).shape == (8, 26)
    with pytest.raises(DataFormatError, match=r"shape \(8, 16\).*\(8, 26\)") as e:
        seq.load_depth(2)
    assert e.value.path.name == "000002.npy"
