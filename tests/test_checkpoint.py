"""Checkpoints: atomic writes survive SIGKILL mid-write; loading never executes pickled code."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dbvio_train.train.checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint_dict,
    restore_rng_state,
    save_checkpoint,
)
from dbvio_train.train.config import TrainConfig
from dbvio_train.train.loop import train

REPO = Path(__file__).resolve().parents[1]


class _Payload:
    """An object whose unpickling would run code (here: create a marker file)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickled_payload_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "code_ran"
    path = tmp_path / "evil.pt"
    torch.save({"format_version": 1, "model": {}, "model_config": {}, "x": _Payload(marker)}, path)
    with pytest.raises(CheckpointError, match="pickled"):
        load_checkpoint_dict(path)
    assert not marker.exists()
    # the same file *would* run code through an unsafe load: the test payload is real
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_truncated_and_foreign_files_are_refused(tmp_path):
    good = save_checkpoint({"model": {"w": torch.ones(3)}, "model_config": {}}, tmp_path / "a.pt")
    data = good.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint_dict(tmp_path / "cut.pt")
    torch.save({"weights": torch.ones(1)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a dbvio checkpoint"):
        load_checkpoint_dict(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint_dict(tmp_path / "missing.pt")
    assert torch.equal(load_checkpoint_dict(good)["model"]["w"], torch.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "cut.pt", "other.pt"]  # no temp files left


def test_rng_states_round_trip_through_a_weights_only_file(tmp_path):
    import random

    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    np.random.normal()  # leave a cached gaussian in numpy's state
    state = capture_rng_state()
    expected = (torch.rand(3), np.random.normal(size=3), [random.random() for _ in range(3)])
    path = save_checkpoint({"model": {}, "model_config": {}, "rng": state}, tmp_path / "r.pt")
    torch.manual_seed(9), np.random.seed(9), random.seed(9)
    restore_rng_state(load_checkpoint_dict(path)["rng"])
    assert torch.equal(torch.rand(3), expected[0])
    np.testing.assert_array_equal(np.random.normal(size=3), expected[1])
    assert [random.random() for _ in range(3)] == expected[2]


# a training run whose 3rd checkpoint write stops half-way (then hangs until killed)
_KILLED_RUN = r"""
import json, sys, time
from pathlib import Path
import torch
torch.set_num_threads(1)
import dbvio_train.train.checkpoint as ck
from dbvio_train.train.config import TrainConfig
from dbvio_train.train.loop import train

out, marker = Path(sys.argv[2]), Path(sys.argv[3])
calls = [0]
def half_then_hang(f, data):
    calls[0] += 1
    if calls[0] < 3:
        f.write(data)
        return
    f.write(data[: len(data) // 2])
    f.flush()
    marker.write_text("writing")
    time.sleep(600)
ck._write_payload = half_then_hang
train(TrainConfig.from_dict(json.loads(Path(sys.argv[1]).read_text())), out, progress=False)
"""


def _tiny_cfg() -> TrainConfig:
    return TrainConfig.from_dict({
        "data": {"kind": "synthetic", "synthetic_seconds": 1.5, "synthetic_height": 32, "synthetic_width": 64,
                 "synthetic_num_train": 2, "stride": 2, "augment": True},
        "model": {"preset": "small", "height": 32, "width": 64, "width_mult": 0.125, "hidden_size": 32,
                  "visual_dim": 64, "imu_dim": 32, "lstm_layers": 1},
        "batch_size": 2, "seq_len": 4, "seed": 5, "checkpoint_every_steps": 1,
        "stages": [{"name": "frontend", "decoder": "single", "epochs": 1, "steps_per_epoch": 4,
                    "lr_schedule": [[0, 1e-3]]}],
    })


def test_sigkill_during_checkpoint_write_keeps_the_previous_one_and_resume_continues(tmp_path):
    cfg = _tiny_cfg()
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg.to_dict()))
    out, marker = tmp_path / "run", tmp_path / "in_write"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(cfg_path), str(out), str(marker)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            if proc.poll() is not None:
                pytest.fail(f"training exited early: {proc.stdout.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the checkpoint write was never reached")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    ckpt_dir = out / "checkpoints"
    leftovers = list(ckpt_dir.glob(".last.pt.*.tmp"))
    assert leftovers  # the half-written temp file is there ...
    last = load_checkpoint_dict(ckpt_dir / "last.pt")  # ... and the previous checkpoint is intact
    assert last["step"] == 2

    # same thread count as the killed run: Adam's first steps amplify float-summation differences
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        resumed = train(cfg, out, progress=False, resume=True)
        reference = train(cfg, tmp_path / "reference", progress=False)
    finally:
        torch.set_num_threads(threads)
    assert resumed.finished and not list(ckpt_dir.glob("*.tmp"))
    assert [r["step"] for r in resumed.history] == [1, 2, 3, 4]
    np.testing.assert_allclose([r["loss"] for r in resumed.history], [r["loss"] for r in reference.history],
                               rtol=1e-6)


def test_git_commit_marks_a_dirty_tree(tmp_path):
    import subprocess

    from dbvio_train.train.checkpoint import git_commit

    assert git_commit(tmp_path) is None  # not a checkout
    run = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)  # noqa: E731
    run("init", "-q")
    (tmp_path / "f.txt").write_text("a")
    run("add", "f.txt")
    run("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "x")
    clean = git_commit(tmp_path)
    assert clean is not None and len(clean) == 40
    (tmp_path / "f.txt").write_text("b")
    assert git_commit(tmp_path) == clean + "-dirty"
