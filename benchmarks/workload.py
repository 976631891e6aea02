"""A synthetic sensor stream for latency and soak runs: frames, depth, IMU blocks.

Frames are 1.5x the network input in each dimension, so pre-processing includes a real
resize (as a camera image would); content is random but fixed (latency does not depend on
it).  The IMU runs at ``imu_per_frame`` x the frame rate; each block holds the samples in
``(t_prev, t]``, as a driver would deliver them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class StreamItem:
    frame: NDArray[np.uint8]
    depth: NDArray[np.float32]
    imu: NDArray[np.float64]
    t_s: float


class SyntheticStream:
    """Endless stream cycling over ``n_frames`` distinct frames (memory stays constant)."""

    def __init__(self, height: int, width: int, frame_rate_hz: float = 10.0, imu_per_frame: int = 10,
                 n_frames: int = 4, seed: int = 0, scale: float = 1.5):
        rng = np.random.default_rng(seed)
        fh, fw = int(round(height * scale)), int(round(width * scale))
        self.frames = [rng.integers(0, 256, (fh, fw, 3), dtype=np.uint8) for _ in range(n_frames)]
        self.depths = [rng.uniform(1.0, 40.0, (fh, fw)).astype(np.float32) for _ in range(n_frames)]
        self.dt_s = 1.0 / frame_rate_hz
        self.imu_per_frame = int(imu_per_frame)
        self.rng = rng
        self.index = 0

    def _imu_block(self, t0: float, t1: float, first: bool) -> NDArray[np.float64]:
        n = self.imu_per_frame
        ts = np.linspace(t0, t1, n + 1)[0 if first else 1:]
        gyro = 0.05 * self.rng.standard_normal((ts.size, 3))
        acc = np.array([0.0, 0.0, 9.81]) + 0.2 * self.rng.standard_normal((ts.size, 3))
        return np.column_stack([ts, gyro, acc])

    def next(self) -> StreamItem:
        i = self.index
        t = i * self.dt_s
        imu = self._imu_block(max(t - self.dt_s, 0.0), t, first=i == 0) if i else self._imu_block(-self.dt_s, 0.0, True)
        k = i % len(self.frames)
        self.index += 1
        return StreamItem(self.frames[k], self.depths[k], imu, t)

    def __iter__(self) -> Iterator[StreamItem]:
        while True:
            yield self.next()
