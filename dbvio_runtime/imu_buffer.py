"""``ImuBuffer``: a frame interval's IMU window from the kept tail and the new block (pure).

The odometer receives the samples that arrived since the previous frame.  It keeps the tail of
the previous block -- from its last sample at or before the previous frame time -- so the next
interval ``[t_prev, t]`` starts covered, and samples beyond ``t`` are kept for the next window,
never lost.  ``ImuBuffer`` holds only the rules (window size, tolerances); the tail itself is
part of the stream state (``OdometerState.imu_tail``) and is passed in and handed back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import ImuWindowError, TimestampError
from .imu import DEFAULT_EDGE_TOLERANCE_S, resample_imu

__all__ = ["ImuBuffer", "ImuWindow"]


def _tail(stream: NDArray[np.float64], t_s: float) -> NDArray[np.float64]:
    """Read-only copy of the rows from the last one at or before ``t_s`` on."""
    keep = int(np.searchsorted(stream[:, 0], t_s, side="right")) - 1 if stream.shape[0] else 0
    out = stream[max(keep, 0):].copy()
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class ImuWindow:
    """One interval's IMU: the resampled ``window`` ``(k+1, 7)``, the raw ``rows`` spanning it
    (for the health checks) and the ``tail`` to keep for the next interval."""

    window: NDArray[np.float64]
    rows: NDArray[np.float64]
    tail: NDArray[np.float64]


@dataclass(frozen=True)
class ImuBuffer:
    """Window rules: ``samples`` = k + 1 per interval; ``edge_tolerance_s`` (how far the IMU may
    miss the interval's ends), ``max_gap_s`` (the longest dropout served inside it)."""

    samples: int
    edge_tolerance_s: float = DEFAULT_EDGE_TOLERANCE_S
    max_gap_s: float = 0.1

    @staticmethod
    def start(block: NDArray[np.float64], t_s: float) -> NDArray[np.float64]:
        """The tail kept after a stream's first frame at ``t_s`` (no window: nothing to infer)."""
        return _tail(block, t_s)

    def join(self, tail: NDArray[np.float64], block: NDArray[np.float64], t_prev: float, t: float) -> ImuWindow:
        """The window of ``[t_prev, t]`` from ``tail`` + ``block`` (validated ``(n, 7)`` rows).

        Raises ``TimestampError`` if the block does not continue the tail, ``ImuWindowError`` if
        the samples do not cover the interval or leave a gap longer than ``max_gap_s`` in it.
        """
        if block.shape[0] and tail.shape[0] and block[0, 0] <= tail[-1, 0]:
            raise TimestampError(f"imu: first sample t={block[0, 0]!r} is not after the previous block's last "
                                 f"t={tail[-1, 0]!r}")
        stream = np.concatenate([tail, block]) if tail.shape[0] else block
        if stream.shape[0] < 2:
            raise ImuWindowError(f"imu: need >= 2 samples spanning [{t_prev}, {t}] s, have {stream.shape[0]}")
        window = resample_imu(stream, t_prev, t, self.samples, edge_tolerance_s=self.edge_tolerance_s)
        i0 = max(int(np.searchsorted(stream[:, 0], t_prev, side="right")) - 1, 0)
        i1 = int(np.searchsorted(stream[:, 0], t, side="left")) + 1
        rows = stream[i0:i1]
        gaps = np.diff(rows[:, 0])
        if gaps.size and gaps.max() > self.max_gap_s:
            raise ImuWindowError(f"imu: a {gaps.max():.4f} s gap between samples inside [{t_prev:.6f}, {t:.6f}] s "
                                 f"exceeds max_imu_gap_s {self.max_gap_s}")
        return ImuWindow(window=window, rows=rows, tail=_tail(stream, t))
