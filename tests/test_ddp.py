"""Data-parallel training: 2 CPU processes (gloo on 127.0.0.1) keep identical parameters."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dbvio_train.train.checkpoint import load_checkpoint_dict

REPO = Path(__file__).resolve().parents[1]

TINY_TOML = """
batch_size = 2
seq_len = 4
seed = 11
checkpoint_every_steps = 0
[data]
kind = "synthetic"
synthetic_seconds = 1.5
synthetic_height = 32
synthetic_width = 64
synthetic_num_train = 2
stride = 2
augment = true
[model]
preset = "small"
height = 32
width = 64
width_mult = 0.125
hidden_size = 32
visual_dim = 64
imu_dim = 32
lstm_layers = 1
[[stages]]
name = "frontend"
decoder = "single"
epochs = 2
steps_per_epoch = 1
lr_schedule = [[0, 1e-3]]
[[stages]]
name = "dual_age"
decoder = "dual"
freeze_frontend = true
epochs = 1
steps_per_epoch = 1
lr_schedule = [[0, 1e-3]]
"""

_RANK = r"""
import json, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from dbvio_train.train.config import TrainConfig
from dbvio_train.train.loop import train
from dataclasses import replace
cfg = TrainConfig.from_dict(json.loads(Path(sys.argv[1]).read_text()))
out = Path(sys.argv[2])
rank = int(sys.argv[3])

# budget hooks that answer differently per rank (as two clocks would): every rank must run rank 0's answer
def before_stage(index, cfg):
    stages = list(cfg.stages)
    stages[index] = replace(stages[index], steps_per_epoch=3 if rank == 0 else 1)
    return replace(cfg, stages=tuple(stages))

res = train(cfg, out, progress=False, before_stage=before_stage, end_stage_early=lambda i, e: rank != 0)
torch.save(res.model.state_dict(), out / f"rank{sys.argv[3]}.pt")
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(rank: int, port: int) -> dict:
    return {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
            "LOCAL_RANK": str(rank), "WORLD_SIZE": "2", "OMP_NUM_THREADS": "1"}


def test_two_gloo_ranks_keep_identical_parameters(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML)
    from dbvio_train.train.config import load_config

    cfg = load_config(cfg_path)
    (tmp_path / "cfg.json").write_text(json.dumps(cfg.to_dict()))
    out = tmp_path / "run"
    out.mkdir()
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", _RANK, str(tmp_path / "cfg.json"), str(out), str(r)],
                              cwd=REPO, env=_env(r, port), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
             for r in range(2)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=180)[0].decode())
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("DDP ranks timed out")
    assert all(p.returncode == 0 for p in procs), "\n".join(l[-3000:] for l in logs)

    p0, p1 = torch.load(out / "rank0.pt", weights_only=True), torch.load(out / "rank1.pt", weights_only=True)
    assert p0.keys() == p1.keys()
    for k in p0:
        assert torch.equal(p0[k], p1[k]), k
    ckpt = load_checkpoint_dict(out / "checkpoints" / "final.pt")
    # 2 + 3 steps: rank 0's budget answers (3 steps in stage 2, no early end), not rank 1's (1 step, end early)
    assert ckpt["meta"]["world_size"] == 2 and ckpt["step"] == 5
    assert len(ckpt["rng_per_rank"]) == 2
    for k in p0:
        assert torch.equal(ckpt["model"][k], p0[k]), k
    # training did move the parameters away from the (shared, broadcast) initialisation
    from dbvio_train.model import DBVIO

    torch.manual_seed(cfg.seed)
    init = DBVIO(cfg.model_config()).state_dict()
    assert any(not torch.equal(init[k], p0[k]) for k in p0 if k.startswith("branch_"))
    # only rank 0 writes the log: one row per step
    assert (out / "metrics.csv").read_text().count("\n") == 1 + 5


@pytest.mark.slow
def test_torchrun_cli_two_processes(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", "-m", "dbvio_train.train.cli", "--config", str(cfg_path),
           "--out", str(out), "--no-progress", "--threads", "1"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "finished after 3 steps" in res.stdout
    assert load_checkpoint_dict(out / "checkpoints" / "final.pt")["meta"]["world_size"] == 2
