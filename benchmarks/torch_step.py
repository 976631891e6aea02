"""The same network in torch: one ``DBVIO.step`` at batch 1, eager fp32 and bf16 autocast.

Both run under ``torch.inference_mode`` with the process's torch thread count (the harness
sets ``torch.set_num_threads(threads)``, the same as onnxruntime's intra-op threads).  The
inputs are already pre-processed tensors, so torch is *not* charged the runtime's glue.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from dbvio_train.model import DBVIO


def step_inputs(model: DBVIO, seed: int = 0) -> tuple[Any, ...]:
    """``(rgb_pair, depth_pair, imu, phi, state)`` at batch 1, in the model's input ranges."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 6, cfg.height, cfg.width, generator=g) - 0.5
    depth = torch.rand(1, 2, cfg.height, cfg.width, generator=g) if cfg.use_dgf else None
    imu = torch.cat([0.05 * torch.randn(1, cfg.imu_samples, 3, generator=g),
                     torch.tensor([0.0, 0.0, 9.81]) + 0.2 * torch.randn(1, cfg.imu_samples, 3, generator=g)], -1)
    phi = 0.01 * torch.randn(1, cfg.imu_samples, 3, generator=g)
    return rgb, depth, imu, phi, model.initial_state(1)


def step_fn(model: DBVIO, bf16: bool = False, seed: int = 0) -> Callable[[], None]:
    """A closure running one step (state carried, as in streaming) in fp32 or bf16 autocast."""
    rgb, depth, imu, phi, state = step_inputs(model, seed)
    holder = [state]

    def run() -> None:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            _, holder[0] = model.step(rgb, depth, imu, phi, holder[0])

    return run


def step_flops(model: DBVIO) -> int:
    """FLOPs of one step (torch.utils.flop_counter: 2 per multiply-add, conv/matmul/attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    rgb, depth, imu, phi, state = step_inputs(model)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model.step(rgb, depth, imu, phi, state)
    return int(counter.get_total_flops())
