"""The trainer's GPU path, where it can run on a CPU: the CUDA check comes before any data is read, fp16 +
GradScaler (the older-GPU precision; CPU autocast fp16 here) trains, checkpoints and resumes its scale,
persistent workers keep the per-epoch augmentation stream, the run records the global batch."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_train.train import loop  # noqa: E402
from dbvio_train.train.checkpoint import load_checkpoint_dict  # noqa: E402
from dbvio_train.train.config import TrainConfig  # noqa: E402
from dbvio_train.train.sources import build_sequences  # noqa: E402
from test_train_loop import tiny_raw  # noqa: E402


@pytest.fixture(scope="module")
def seqs():
    return build_sequences(TrainConfig.from_dict(tiny_raw()).data, "train")


def test_cuda_is_checked_before_the_data_is_prepared(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    touched = []
    import dbvio_train.train.sources as sources

    monkeypatch.setattr(sources, "build_sequences", lambda *a, **k: touched.append(1) or [])
    raw = tiny_raw(device="cuda")
    with pytest.raises(loop.TrainingError, match="no CUDA device"):
        loop.train(TrainConfig.from_dict(raw), tmp_path, progress=False)
    assert not touched


def test_fp16_grad_scaler_path_trains_and_resumes(seqs, tmp_path, monkeypatch):
    monkeypatch.setattr(loop, "resolve_precision", lambda mode, dev: "fp16")  # as on a pre-Ampere GPU
    raw = tiny_raw()
    raw["stages"] = raw["stages"][:1]
    raw["stages"][0]["steps_per_epoch"] = 3
    cfg = TrainConfig.from_dict(raw)
    full = loop.train(cfg, tmp_path / "full", seqs, progress=False)
    assert all(np.isfinite(r["loss"]) for r in full.history)
    ck = load_checkpoint_dict(full.checkpoint_path)
    assert ck["meta"]["precision"]["frontend"] == {"amp": "auto", "bf16": False, "dtype": "fp16", "grad_scaler": True}
    assert ck["grad_scaler"]["scale"] > 0 and ck["meta"]["global_batch"] == cfg.batch_size
    part = loop.train(cfg, tmp_path / "part", seqs, progress=False, stop_after_steps=1)
    assert not part.finished
    res = loop.train(cfg, tmp_path / "part", seqs, progress=False, resume=True)
    np.testing.assert_allclose([r["loss"] for r in res.history], [r["loss"] for r in full.history], rtol=1e-5)


def test_make_precision():
    ctx, scaler = loop.make_precision("cpu", "fp32")
    assert scaler is None
    ctx, scaler = loop.make_precision("cpu", "bf16")
    assert scaler is None and ctx.fast_dtype == torch.bfloat16
    ctx, scaler = loop.make_precision("cpu", "fp16")
    assert isinstance(scaler, torch.amp.GradScaler) and ctx.fast_dtype == torch.float16
    assert loop.cuda_setup(torch.device("cpu")) == {}


def test_persistent_workers_give_the_in_process_loss_curve(seqs, tmp_path):
    """The epoch travels with the sampler's keys, so workers that persist across epochs augment as epoch e."""
    raw = tiny_raw()
    raw["stages"] = [dict(raw["stages"][0], epochs=2, steps_per_epoch=2)]
    base = loop.train(TrainConfig.from_dict(raw), tmp_path / "a", seqs, progress=False)
    raw["num_workers"] = 2
    work = loop.train(TrainConfig.from_dict(raw), tmp_path / "b", seqs, progress=False)
    np.testing.assert_allclose([r["loss"] for r in work.history], [r["loss"] for r in base.history], rtol=1e-5)


def test_flownet_initialisation_from_a_checkpoint_in_the_public_layout(seqs, tmp_path):
    """config flownet_init: a file in the flownets_bn checkpoint layout ({"arch", "state_dict": module.convN...,
    plus decoder keys}) initialises both encoders through load_flownet_state_dict; paths are config-relative."""
    from dbvio_train.model import DBVIO
    from dbvio_train.train.config import load_config

    raw = tiny_raw()
    mcfg = TrainConfig.from_dict(raw).model_config()
    enc = DBVIO(mcfg).rgb_encoder.state_dict()
    g = torch.Generator().manual_seed(7)
    sd = {f"module.{k}": (torch.randn(v.shape, generator=g) if v.is_floating_point() else v) for k, v in enc.items()}
    sd["module.predict_flow6.weight"] = torch.randn(2, 4, 3, 3, generator=g)
    (tmp_path / "exp").mkdir()
    torch.save({"arch": "flownets_bn", "div_flow": 20, "state_dict": sd}, tmp_path / "exp" / "flownets_bn.pth.tar")
    cfg_text = f"""
flownet_init = "flownets_bn.pth.tar"
batch_size = 2
seq_len = 4
seed = 3
[data]
kind = "synthetic"
synthetic_seconds = 1.5
synthetic_height = 32
synthetic_width = 64
[model]
{chr(10).join(f'{k} = {v!r}'.replace("'", '"') for k, v in raw["model"].items())}
[[stages]]
name = "frontend"
epochs = 1
steps_per_epoch = 1
lr_schedule = [[0, 1e-12]]
"""
    (tmp_path / "exp" / "c.toml").write_text(cfg_text)
    cfg = load_config(tmp_path / "exp" / "c.toml")
    assert cfg.flownet_init == str((tmp_path / "exp" / "flownets_bn.pth.tar").resolve())
    res = loop.train(cfg, tmp_path / "run", seqs, progress=False)
    ck = load_checkpoint_dict(res.checkpoint_path)
    init = ck["meta"]["flownet_init"]
    assert init["rgb_encoder"] > 0 and init["depth_encoder"] > 0 and len(init["sha256"]) == 64
    w = ck["model"]["rgb_encoder.conv2.0.weight"]
    torch.testing.assert_close(w, sd["module.conv2.0.weight"], atol=1e-9, rtol=0)  # lr 1e-12: still the file's
    torch.testing.assert_close(ck["model"]["depth_encoder.conv1.0.weight"][:, 0], sd["module.conv1.0.weight"][:, :3].mean(1),
                               atol=1e-9, rtol=0)
    bad = tmp_path / "exp" / "c.toml"
    bad.write_text(cfg_text.replace("flownets_bn.pth.tar", "missing.pth"))
    with pytest.raises(Exception, match="missing.pth"):
        loop.train(load_config(bad), tmp_path / "run2", seqs, progress=False)
