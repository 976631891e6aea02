"""Fault injection into the data loaders: every corrupt input is an error naming the file (and
the line, for text files) -- never silent garbage.  Extends test_data_euroc / test_data_kitti /
test_runtime_torchfree with the cases they do not cover, across the three readers:
the runtime's ``euroc_reader`` (dbvio-run), the training EuRoC loader and the KITTI loader.

Documented skip policy (not an error): KITTI OXTS records with a timestamp but no data file,
duplicate or unsorted OXTS stamps are repaired with a warning (tests in test_data_kitti.py).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from dbvio_runtime.errors import DataFormatError
from dbvio_runtime.euroc_reader import EurocSequence
from runtime_streams import make_stream, write_euroc

FAULTS = {"injected": 0}


class _Evil:
    def __reduce__(self):
        return (Path.touch, (Path("/tmp/dbvio_loader_fault_code_ran"),))


def _rewrite_line(csv: Path, line_no: int, fn) -> None:
    lines = csv.read_text().splitlines()
    lines[line_no - 1] = fn(lines[line_no - 1])
    csv.write_text("\n".join(lines) + "\n")


@pytest.fixture
def runtime_seq(tmp_path):
    root = tmp_path / "seq"
    write_euroc(make_stream(6, seed=4), root)
    return root / "mav0"


# line 1 of each CSV is the header: data rows start at line 2
RUNTIME_CSV_FAULTS = {
    "cam_truncated_row": ("cam0/data.csv", 3, lambda s: s.split(",")[0], "EuRoC cam0 row: expected 2"),
    "cam_bad_timestamp": ("cam0/data.csv", 4, lambda s: "12x" + s, "not an integer"),
    "cam_backwards": ("cam0/data.csv", 5, lambda s: "1," + s.split(",")[1], "increasing"),
    "imu_nan": ("imu0/data.csv", 7, lambda s: s.rsplit(",", 1)[0] + ",nan", "NaN"),
    "imu_inf": ("imu0/data.csv", 8, lambda s: s.rsplit(",", 1)[0] + ",inf", "NaN or Inf"),
    "imu_text": ("imu0/data.csv", 9, lambda s: s.rsplit(",", 1)[0] + ",9.8.1", "non-numeric"),
    "imu_cut_mid_row": ("imu0/data.csv", 10, lambda s: s[: len(s) // 2].rstrip(",").rsplit(",", 1)[0], "EuRoC imu0 row: expected 7"),
    "imu_binary": ("imu0/data.csv", 11, lambda s: "\udcff\x00\x01", "expected 7|not an integer"),
    "depth_timestamp_mismatch": ("depth0/data.csv", 3, lambda s: str(int(s.split(",")[0]) + 1) + "," + s.split(",")[1],
                                 "equal the camera"),
}


@pytest.mark.parametrize("fault", sorted(RUNTIME_CSV_FAULTS))
def test_runtime_reader_csv_faults_name_file_and_line(runtime_seq, fault):
    rel, line, fn, match = RUNTIME_CSV_FAULTS[fault]
    csv = runtime_seq / rel
    if fault == "imu_binary":
        lines = csv.read_bytes().split(b"\n")
        lines[line - 1] = b"\xff\x00\x01"
        csv.write_bytes(b"\n".join(lines))
    else:
        _rewrite_line(csv, line, fn)
    with pytest.raises(DataFormatError, match=match) as e:
        EurocSequence.open(runtime_seq.parent)
    assert e.value.path == csv
    if fault != "depth_timestamp_mismatch":  # a whole-file property: no single line to blame
        assert e.value.line == line
    FAULTS["injected"] += 1


def test_runtime_reader_truncated_file_and_empty_file(runtime_seq):
    csv = runtime_seq / "imu0" / "data.csv"
    data = csv.read_bytes()
    csv.write_bytes(data[: int(len(data) * 0.6)])  # cut mid-row, like a full disk
    with pytest.raises(DataFormatError) as e:
        EurocSequence.open(runtime_seq.parent)
    assert e.value.path == csv and e.value.line == csv.read_text().count("\n") + 1
    csv.write_text("#timestamp\n")
    with pytest.raises(DataFormatError, match="no data rows"):
        EurocSequence.open(runtime_seq.parent)
    FAULTS["injected"] += 2


def test_runtime_reader_image_and_depth_faults(runtime_seq, tmp_path):
    seq = EurocSequence.open(runtime_seq.parent)
    seq.frame_files[1].unlink()
    seq.frame_files[2].write_bytes(seq.frame_files[3].read_bytes()[:40])  # truncated PNG
    for i in (1, 2):
        with pytest.raises(DataFormatError, match="cannot read image") as e:
            seq.load_rgb(i)
        assert e.value.path == seq.frame_files[i]
    d = seq.depth_files
    d[0].unlink()
    d[1].write_bytes(d[2].read_bytes()[:60])  # truncated .npy
    np.save(d[2], np.zeros((4, 4), dtype=np.int32))  # wrong dtype
    with open(d[3], "wb") as f:
        np.save(f, np.array([_Evil()], dtype=object), allow_pickle=True)  # pickled payload
    for i, match in [(0, "missing depth"), (1, "unreadable"), (2, "float"), (3, "unreadable")]:
        with pytest.raises(DataFormatError, match=match) as e:
            seq.load_depth(i)
        assert e.value.path == d[i]
    assert not Path("/tmp/dbvio_loader_fault_code_ran").exists()
    FAULTS["injected"] += 6


# ------------------------------------------------------------------ training-side EuRoC loader
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def euroc_seq(tmp_path):
    pytest.importorskip("yaml")
    from test_data_euroc import _write_fixture

    path = DATA / "V102_groundtruth.csv"
    if not path.is_file():
        pytest.skip("../shared/data/V102_groundtruth.csv absent")
    with open(path) as f:
        lines = f.readlines()[1:80]
    root = tmp_path / "V1"
    _write_fixture(root, lines)
    return root


@pytest.mark.parametrize("fault", ["gt_nan", "cam_truncated", "gt_text"])
def test_training_euroc_text_faults_name_file_and_line(euroc_seq, fault):
    from dbvio_train.data.euroc import load_euroc

    mav = euroc_seq / "mav0"
    gt = mav / "state_groundtruth_estimate0" / "data.csv"
    csv, line = {"gt_nan": (gt, 5), "gt_truncated": (gt, 6), "gt_text": (gt, 7),
                 "cam_truncated": (mav / "cam0" / "data.csv", 3), "imu_cut_last_row": (mav / "imu0" / "data.csv", None)}[fault]
    if fault == "gt_nan":
        _rewrite_line(csv, line, lambda s: s.replace(s.split(",")[2], "nan", 1))
    elif fault == "gt_truncated":
        _rewrite_line(csv, line, lambda s: ",".join(s.split(",")[:5]))
    elif fault == "gt_text":
        _rewrite_line(csv, line, lambda s: s.replace(s.split(",")[3], "1.2.3", 1))
    elif fault == "cam_truncated":
        _rewrite_line(csv, line, lambda s: s.split(",")[0])
    else:
        text = csv.read_text().rstrip("\n")
        csv.write_text(text[: text.rindex(",")])  # the file ends mid-row (6 of 7 fields)
        line = len(text.splitlines())
    with pytest.raises(DataFormatError) as e:
        load_euroc(euroc_seq)
    assert e.value.path == csv and e.value.line == line, str(e.value)
    FAULTS["injected"] += 1


@pytest.mark.parametrize("fault", ["gt_truncated", "imu_cut_last_row"])
def test_training_euroc_truncated_records_are_dropped_and_reported(euroc_seq, fault):
    """A truncated IMU / GT row is dropped (the sequence splits where that leaves a hole), named by file:line."""
    from dbvio_train.data.euroc import load_euroc

    mav = euroc_seq / "mav0"
    if fault == "gt_truncated":
        csv, line = mav / "state_groundtruth_estimate0" / "data.csv", 6
        _rewrite_line(csv, line, lambda s: ",".join(s.split(",")[:5]))
    else:
        csv = mav / "imu0" / "data.csv"
        text = csv.read_text().rstrip("\n")
        csv.write_text(text[: text.rindex(",")])  # the file ends mid-row (6 of 7 fields)
        line = len(text.splitlines())
    with pytest.warns(UserWarning, match="truncated") as w:
        seq = load_euroc(euroc_seq)
    assert any(f"{csv}:{line}:" in str(x.message) for x in w)
    assert any(f"{csv}:{line}:" in d for d in seq.dropped) and len(seq) >= 2
    FAULTS["injected"] += 1


def test_training_euroc_image_and_depth_faults(euroc_seq):
    from dbvio_train.data.euroc import load_euroc

    seq = load_euroc(euroc_seq)
    seq.frame_files[0].unlink()
    with pytest.raises(DataFormatError, match="missing image") as e:
        seq.load_rgb(0)
    assert e.value.path == seq.frame_files[0]
    seq.frame_files[2].write_bytes(seq.frame_files[1].read_bytes()[:30])
    with pytest.raises(DataFormatError, match="decode") as e:
        seq.load_rgb(2)
    assert e.value.path == seq.frame_files[2]
    # a pickled depth .npy is refused, its payload never runs
    mav = euroc_seq / "mav0"
    (mav / "depth0" / "data").mkdir(parents=True)
    rows = []
    for ln in (mav / "cam0" / "data.csv").read_text().splitlines()[1:]:
        stem = ln.split(",")[0]
        p = mav / "depth0" / "data" / (stem + ".npy")
        np.save(p, np.array([_Evil()], dtype=object), allow_pickle=True)
        rows.append(f"{stem},{p.name}")
    (mav / "depth0" / "data.csv").write_text("#t,f\n" + "\n".join(rows) + "\n")
    seq = load_euroc(euroc_seq)
    with pytest.raises(DataFormatError, match="depth") as e:
        seq.load_depth(0)
    assert e.value.path.suffix == ".npy"
    assert not Path("/tmp/dbvio_loader_fault_code_ran").exists()
    FAULTS["injected"] += 3


# ------------------------------------------------------------------ KITTI
@pytest.fixture
def kitti_paths(tmp_path):
    from test_data_kitti import N_FRAMES, write_fixture

    gt, times = DATA / "KITTI_00_gt.txt", DATA / "KITTI_00_gt_times.txt"
    if not gt.is_file() or not times.is_file():
        pytest.skip("../shared/data/KITTI_00_gt.txt absent")
    rows = gt.read_text().splitlines(keepends=True)[:N_FRAMES]
    t = np.array([float(x) for x in times.read_text().split()[:N_FRAMES]])
    return write_fixture(tmp_path, rows, t)


def _load_kitti(paths):
    from dbvio_train.data.kitti import load_kitti

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_kitti(paths["odometry"], "00", raw_root=paths["raw"])


@pytest.mark.parametrize("fault", ["poses_truncated", "times_text", "oxts_inf", "first_image_corrupt"])
def test_kitti_faults_name_file_and_line(kitti_paths, fault):
    p = kitti_paths
    poses = p["odometry"] / "poses" / "00.txt"
    if fault == "poses_truncated":
        target, line = poses, 4
        _rewrite_line(poses, 4, lambda s: " ".join(s.split()[:11]))
    elif fault == "times_text":
        target, line = p["seq"] / "times.txt", 3
        _rewrite_line(target, 3, lambda s: "zero")
    elif fault == "oxts_inf":
        target, line = p["drive"] / "oxts" / "data" / "0000000004.txt", 1
        v = target.read_text().split()
        v[11] = "inf"
        target.write_text(" ".join(v) + "\n")
    else:
        target, line = sorted((p["seq"] / "image_2").glob("*.png"))[0], None
        target.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 20)
    with pytest.raises(DataFormatError) as e:
        _load_kitti(p)
    assert e.value.path == target and e.value.line == line, str(e.value)
    if fault == "poses_truncated":  # the reader names the kind of row
        assert "KITTI pose row: expected 12 fields, got 11" in str(e.value)
    FAULTS["injected"] += 1


def test_kitti_later_image_corrupt_is_reported_on_load(kitti_paths):
    seq = _load_kitti(kitti_paths)
    f = seq.frame_files[5]
    f.write_bytes(f.read_bytes()[:50])
    with pytest.raises(DataFormatError, match="decode") as e:
        seq.load_rgb(5)
    assert e.value.path == f
    FAULTS["injected"] += 1


@pytest.fixture(autouse=True, scope="module")
def _print_counts():
    yield
    print(f"\n[reliability] loader faults injected: {FAULTS['injected']}")
