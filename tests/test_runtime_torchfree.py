"""The runtime without torch: ``dbvio-run`` in a subprocess where torch cannot be imported
reproduces the torch model's trajectory on a EuRoC-layout sequence; reader and CLI details."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from dbvio_runtime.errors import DataFormatError  # noqa: E402
from dbvio_runtime.euroc_reader import EurocSequence  # noqa: E402
from dbvio_runtime.geometry import accumulate_poses, se3_exp_rt, se3_relative, se3_to_rotvec_trans  # noqa: E402
from dbvio_runtime.imu import gravity_alignment  # noqa: E402
from dbvio_runtime.trajectory_io import read_kitti, read_times, read_tum  # noqa: E402
from runtime_streams import R_BC, make_stream, ns_rounded, torch_reference_poses  # noqa: E402
from runtime_streams import write_euroc  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent("""
    import importlib.abc, sys
    BLOCKED = ("torch", "onnx", "onnxscript", "dbvio_train", "export", "scipy", "matplotlib")

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is blocked in this torch-free test")
            return None

    sys.meta_path.insert(0, Block())
    for name in list(sys.modules):
        if name.split(".")[0] in BLOCKED:
            del sys.modules[name]
    from dbvio_runtime.cli import main
    rc = main(sys.argv[1:])
    leaked = sorted({m.split(".")[0] for m in sys.modules} & set(BLOCKED))
    print("LEAKED", leaked)
    sys.exit(rc if not leaked else 3)
""")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    stream = ns_rounded(make_stream(101, seed=21))
    root = tmp_path_factory.mktemp("seq") / "V_test"
    write_euroc(stream, root)
    return stream, root


def test_torch_free_dbvio_run_reproduces_the_torch_trajectory(full, sequence, tmp_path):
    model, model_dir = full
    stream, seq_dir = sequence
    out = tmp_path / "traj.txt"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(model_dir), str(seq_dir), "--out", str(out), "--quiet",
                           "--threads", "1"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "LEAKED []" in proc.stdout
    tum = read_tum(out)
    np.testing.assert_allclose(tum.times_s, stream.frame_times_s, atol=1e-9)
    # the CLI aligns the IMU of [t0 - 1 ms, t0 + 0.5 s] with gravity, as the training side does
    t0 = stream.frame_times_s[0]
    sel = (stream.imu[:, 0] >= t0 - 1e-3) & (stream.imu[:, 0] <= t0 + 0.5)
    R0 = gravity_alignment(stream.imu[sel, 4:7]) @ R_BC
    ref = torch_reference_poses(model, stream, R0, R_BC)
    got_rel = se3_to_rotvec_trans(se3_relative(tum.T_world_cam[:-1], tum.T_world_cam[1:]))
    assert np.abs(got_rel - ref).max() <= 1e-4
    ref_traj = accumulate_poses(se3_exp_rt(ref))
    assert np.abs(tum.T_world_cam[:, :3, 3] - ref_traj[:, :3, 3]).max() <= 1e-3


def test_reader_reads_rgb_and_blocks(sequence):
    stream, seq_dir = sequence
    seq = EurocSequence.open(seq_dir)
    assert len(seq) == len(stream.frames)
    np.testing.assert_array_equal(seq.load_rgb(3), stream.frames[3])  # BGR on disk, RGB here
    np.testing.assert_array_equal(seq.load_depth(3), stream.depths[3])
    for (i, t, blk), ref in zip(seq.imu_blocks(), stream.blocks):
        np.testing.assert_array_equal(blk, ref)


def test_cli_kitti_format_writes_times(full, sequence, tmp_path):
    from dbvio_runtime.cli import main

    _, model_dir = full
    stream, seq_dir = sequence
    out = tmp_path / "traj.kitti"
    assert main([str(model_dir), str(seq_dir), "--out", str(out), "--format", "kitti", "--quiet"]) == 0
    assert read_kitti(out).T_world_cam.shape == (len(stream.frames), 4, 4)
    np.testing.assert_allclose(read_times(out.with_suffix(".times.txt")), stream.frame_times_s, atol=1e-9)


def test_reader_errors_name_file_and_line(sequence, tmp_path):
    import shutil

    _, seq_dir = sequence
    bad = tmp_path / "bad"
    shutil.copytree(seq_dir, bad)
    csv = bad / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 2)[0]  # truncated row
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"imu0/data.csv:6"):
        EurocSequence.open(bad)
    lines[5] = lines[4]  # duplicated stamp
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"data.csv:6.*increasing"):
        EurocSequence.open(bad)


def test_cli_reports_a_model_that_needs_depth(full, sequence, tmp_path, capsys):
    import shutil

    from dbvio_runtime.cli import main

    _, model_dir = full
    _, seq_dir = sequence
    nodepth = tmp_path / "nodepth"
    shutil.copytree(seq_dir, nodepth)
    shutil.rmtree(nodepth / "mav0" / "depth0")
    assert main([str(model_dir), str(nodepth), "--out", str(tmp_path / "t.txt"), "--quiet"]) == 2
    assert "needs depth" in capsys.readouterr().err


def test_cli_gravity_window_matches_the_training_side():
    from dbvio_runtime.cli import GRAVITY_ALIGN_WINDOW_S
    from dbvio_runtime.imu import GRAVITY_ALIGN_WINDOW_S as SHARED_WINDOW_S
    from dbvio_runtime.imu import initial_camera_attitude
    from dbvio_train.data.synthetic import make_sequence

    assert GRAVITY_ALIGN_WINDOW_S == SHARED_WINDOW_S
    # the training side's AGE start is the same function dbvio-run calls
    seq = make_sequence("car", seconds=2.0, height=16, width=32, seed=4)
    np.testing.assert_array_equal(seq.initial_attitude,
                                  initial_camera_attitude(seq.imu, seq.times_s[0], seq.R_bc, GRAVITY_ALIGN_WINDOW_S))


def test_importing_the_runtime_is_light():
    """Importing the runtime loads NumPy and nothing else outside the standard library: onnxruntime,
    OpenCV and the rest load when a model or a depth source needs them.  (An import *time* bound
    here measured the machine's load, not the import: it failed beside a training run.)"""
    code = ("import sys; before = set(sys.modules); import dbvio_runtime, dbvio_runtime.odometer, "
            "dbvio_runtime.manifest, dbvio_runtime.depth, dbvio_runtime.cli; "
            "top = {m.split('.')[0] for m in set(sys.modules) - before}; "
            "print(sorted(t for t in top if t not in sys.stdlib_module_names and not t.startswith('_')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "['dbvio_runtime', 'numpy']"


def test_public_names_are_the_real_classes_and_type_checkers_see_them():
    """``dbvio_runtime``'s lazy exports (odometer, state, options, depth sources, camera, ...) resolve to the
    defining modules' objects, and each is imported under ``TYPE_CHECKING`` so type checkers see the real type."""
    import ast
    import importlib

    import dbvio_runtime

    for name in ("OdometerState", "OnnxDepthSource", "StereoDepthSource", "CameraModel", "ExportError"):
        assert name in dbvio_runtime.__all__
    for name, module in dbvio_runtime._LAZY.items():
        assert getattr(dbvio_runtime, name) is getattr(importlib.import_module(module, "dbvio_runtime"), name)
    tree = ast.parse(Path(dbvio_runtime.__file__).read_text())
    typed = {(f".{node.module}", a.name) for block in tree.body
             if isinstance(block, ast.If) and getattr(block.test, "id", None) == "TYPE_CHECKING"
             for node in block.body if isinstance(node, ast.ImportFrom) for a in node.names}
    assert typed == {(m, n) for n, m in dbvio_runtime._LAZY.items()}
