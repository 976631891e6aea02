"""Validation during training: every N epochs on held-out sequences, best checkpoint per stage by the stated rule."""

from __future__ import annotations

import csv

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_train.train import loop  # noqa: E402
from dbvio_train.train.checkpoint import load_checkpoint_dict  # noqa: E402
from dbvio_train.train.config import TrainConfig  # noqa: E402
from dbvio_train.train.sources import build_sequences  # noqa: E402
from test_train_loop import tiny_raw  # noqa: E402


def test_validation_every_epoch_keeps_the_best_checkpoint(tmp_path):
    raw = tiny_raw(val_every_epochs=1, best_metric="t_rel")
    raw["stages"] = [dict(raw["stages"][0], epochs=3, steps_per_epoch=1)]
    cfg = TrainConfig.from_dict(raw)
    train, val = build_sequences(cfg.data, "train"), build_sequences(cfg.data, "val")
    res = loop.train(cfg, tmp_path, train, progress=False, val_sequences=val)
    rows = list(csv.DictReader((tmp_path / "validation.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert all(r["metric"] == "ate" for r in rows)  # 1.5 s runs are shorter than KITTI's segments: ATE, as stated
    vals = [float(r["value"]) for r in rows]
    best_epoch = int(np.argmin(vals))  # ties: the earlier (argmin's first)
    meta = load_checkpoint_dict(res.checkpoint_path)["meta"]["validation"]
    assert meta["best"]["frontend"]["epoch"] == best_epoch and "lowest mean t_rel" in meta["rule"]
    best = load_checkpoint_dict(tmp_path / "checkpoints" / "best_frontend.pt")
    assert best["step"] == best_epoch + 1 and len(meta["history"]) == 3
