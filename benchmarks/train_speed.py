"""Training-side speed: synthetic rendering, the window loader, and train steps fp32 vs bf16.

All on the small config (the one that trains on 2 cores) over a synthetic ``car`` run:
rendering frames/s (first access renders), loader windows/s (``VioWindowDataset`` through a
``DataLoader`` with 0 workers, frames already rendered), and train-step windows/s (forward,
``pose_loss``, backward, AdamW step) with and without bf16 autocast, at the demo's batch and
window length (``configs/demo.toml``: 8 x 6 frames), fp32 and bf16 steps interleaved so that
load changes hit both.  If the loader's rate is well above the train step's, the trainer is
never starved.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def measure_training(threads: int = 2, seconds: float = 6.0, seq_len: int = 6, batch: int = 8,
                     steps: int = 6) -> dict[str, Any]:
    """Rates in items per second (frames for rendering, windows for loader and train step)."""
    import torch
    from torch.utils.data import DataLoader

    from dbvio_train.data.synthetic.world import make_sequence
    from dbvio_train.data.windows import VioWindowDataset
    from dbvio_train.losses import pose_loss
    from dbvio_train.model import DBVIO
    from dbvio_train.model.config import ModelConfig

    torch.set_num_threads(threads)
    cfg = ModelConfig.small()
    seq = make_sequence("car", seconds=seconds, height=cfg.height, width=cfg.width, seed=3)
    n = len(seq.times_s)
    t0 = time.perf_counter()
    for i in range(n):
        seq.load_rgb(i)
    render_fps = n / (time.perf_counter() - t0)

    t0 = time.perf_counter()
    ds = VioWindowDataset([seq], seq_len=seq_len, stride=1, k=cfg.imu_samples - 1, height=cfg.height,
                          width=cfg.width, use_depth=cfg.use_dgf, depth_norm=cfg.depth_normalisation)
    build_s = time.perf_counter() - t0
    loader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=0, drop_last=True)
    t0 = time.perf_counter()
    count = 0
    for _ in range(3):
        for b in loader:
            count += b["rgb"].shape[0]
    loader_wps = count / (time.perf_counter() - t0)

    batches = [b for _, b in zip(range(2), loader)]
    out: dict[str, Any] = {"config": "small", "batch": batch, "seq_len": seq_len, "threads": threads,
                           "render_frames_per_s": round(render_fps, 1), "dataset_build_s": round(build_s, 2),
                           "loader_windows_per_s": round(loader_wps, 1)}
    runners = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        torch.manual_seed(0)
        model = DBVIO(cfg).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step(b: dict, model=model, opt=opt, bf16=bf16) -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                pred, _ = model(b["rgb"], b["depth"] if cfg.use_dgf else None, b["imu"][..., :6] if b["imu"].shape[-1] > 6
                                else b["imu"], b["phi"])
            loss = pose_loss(pred.float(), b["rel_pose"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        step(batches[0])  # warm-up
        runners[name] = step
    times: dict[str, list[float]] = {name: [] for name in runners}
    for i in range(steps):  # interleaved: fp32, bf16, fp32, ...
        for name, step in runners.items():
            t0 = time.perf_counter()
            step(batches[i % len(batches)])
            times[name].append(time.perf_counter() - t0)
    for name, ts in times.items():
        out[f"train_{name}_windows_per_s"] = round(batch / float(np.median(ts)), 2)
        out[f"train_{name}_step_ms"] = round(float(np.median(ts)) * 1e3, 1)
    out["loader_over_train_fp32"] = round(out["loader_windows_per_s"] / out["train_fp32_windows_per_s"], 1)
    out["bf16_speedup"] = round(out["train_bf16_windows_per_s"] / out["train_fp32_windows_per_s"], 2)
    return out
