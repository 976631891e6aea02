"""Inertial encoders: f~_i from raw IMU (k+1 x 6) and f_i from raw IMU + AGE attitude (k+1 x 9).

VS-VIO's inertial encoder: three 1-D convs (kernel 3) over the k+1 samples, BatchNorm,
LeakyReLU(0.1), flatten, linear.  Input channel order follows dbvio's IMU arrays without
the time column: ``[gyro_xyz rad/s, acc_xyz m/s^2]``, then (AGE) ``phi_xyz rad``.

A fixed per-channel scale (a buffer, so it is exported inside the graph and not learned)
brings the raw units to order one: gyro as is, acc / g, phi / pi.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dbvio_runtime.errors import InputError
from dbvio_runtime.imu import GRAVITY_M_S2

from .encoders import scaled_channels

#: per-channel input scale: gyro (rad/s), acc (m/s^2), AGE attitude phi (rad)
GYRO_SCALE = 1.0
ACC_SCALE = 1.0 / GRAVITY_M_S2
PHI_SCALE = 1.0 / math.pi


class InertialEncoder(nn.Module):
    """``(B, k+1, in_ch) -> (B, out_dim)``; ``in_ch`` 6 (raw) or 9 (raw + AGE phi)."""

    def __init__(self, in_ch: int, num_samples: int, out_dim: int, width_mult: float = 1.0, dropout: float = 0.0):
        super().__init__()
        if in_ch not in (6, 9):
            raise InputError(f"InertialEncoder: in_ch must be 6 (gyro, acc) or 9 (+ phi), got {in_ch}")
        self.in_ch = in_ch
        self.num_samples = int(num_samples)
        scale = [GYRO_SCALE] * 3 + [ACC_SCALE] * 3 + [PHI_SCALE] * (in_ch - 6)
        self.register_buffer("input_scale", torch.tensor(scale, dtype=torch.float32), persistent=False)
        chans = [in_ch] + [scaled_channels(c, width_mult) for c in (64, 128, 256)]
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv1d(a, b, kernel_size=3, padding=1), nn.BatchNorm1d(b), nn.LeakyReLU(0.1, inplace=True),
                       nn.Dropout(dropout)]
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(chans[-1] * self.num_samples, out_dim)

    def forward(self, imu: Tensor) -> Tensor:
        if imu.ndim != 3 or imu.shape[1] != self.num_samples or imu.shape[2] != self.in_ch:
            raise InputError(
                f"InertialEncoder: expected (B, {self.num_samples}, {self.in_ch}), got {tuple(imu.shape)}"
            )
        x = (imu * self.input_scale.to(imu.dtype)).transpose(1, 2)  # (B, C, k+1)
        return self.proj(torch.flatten(self.conv(x), 1))
