"""Per-step log of a run (``dbvio-run --steps-out FILE.csv``): outputs, variances, health.

Why: the trajectory file holds poses only; a downstream check (the demo's NEES, a user's
log of degraded steps) needs each step's network outputs, predicted variances and status.
One CSV row per accepted frame (the first frame included, with zeros), columns
:data:`COLUMNS`: time, the :class:`~dbvio_runtime.health.StepStatus` value and names, the
depth coverage (empty without depth), ``[rotvec, trans]`` of the step, the diagonal of its
covariance and of the propagated pose covariance (empty for models without uncertainty heads).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from .errors import DataFormatError
from .health import StepStatus

_AX = ("rx", "ry", "rz", "tx", "ty", "tz")
COLUMNS = ("t_s", "status", "flags", "depth_coverage", *_AX, *(f"var_{a}" for a in _AX),
           *(f"pose_var_{a}" for a in _AX))


def status_names(status: StepStatus | int) -> str:
    """``"OK"`` or the raised flags joined by ``|`` (e.g. ``"IMU_SATURATED|TEXTURELESS"``)."""
    st = StepStatus(int(status))
    return "|".join(f.name for f in StepStatus if f and f in st) or "OK"


class StepLog:
    """Write one row per :class:`~dbvio_runtime.odometer.StepResult` (use as a context manager)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f: IO[str] = open(self.path, "w", newline="", encoding="utf-8")
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)

    def __call__(self, result: Any) -> None:
        def diag(m: NDArray | None) -> list[str]:
            return [""] * 6 if m is None else [repr(float(v)) for v in np.diag(m)]

        cov = "" if result.depth_coverage is None else f"{result.depth_coverage:.6g}"
        self._w.writerow([repr(float(result.t_s)), int(result.status), status_names(result.status), cov,
                          *(repr(float(v)) for v in np.concatenate([result.rotvec, result.trans])),
                          *diag(result.covariance), *diag(result.pose_covariance)])

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "StepLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_steps(path: str | Path) -> dict[str, NDArray]:
    """The log as arrays: ``t_s (N,)``, ``status (N,)`` int, ``depth_coverage (N,)`` (NaN: none),
    ``outputs (N, 6)``, ``var (N, 6)`` and ``pose_var (N, 6)`` (NaN without uncertainty heads)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != COLUMNS:
        raise DataFormatError("not a dbvio step log (header differs)", str(path), 1)
    num = lambda s: float(s) if s else np.nan  # noqa: E731
    try:
        body = [[num(v) if k != 2 else 0.0 for k, v in enumerate(r)] for r in rows[1:]]
    except ValueError as e:
        raise DataFormatError(f"bad number: {e}", str(path), None) from None
    a = np.array(body, dtype=np.float64).reshape(-1, len(COLUMNS))
    return {"t_s": a[:, 0], "status": a[:, 1].astype(np.int64), "depth_coverage": a[:, 3],
            "outputs": a[:, 4:10], "var": a[:, 10:16], "pose_var": a[:, 16:22]}
