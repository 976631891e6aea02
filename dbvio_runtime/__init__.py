"""dbvio-runtime: torch-free streaming inference for DB-VIO (onnxruntime, NumPy, OpenCV).

``from dbvio_runtime import Odometer`` is the application entry point.  Heavy modules
(onnxruntime, OpenCV) load lazily on first use so ``import dbvio_runtime`` stays cheap.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from .errors import (
    CalibrationError,
    CameraMismatchError,
    DataFormatError,
    DbvioRuntimeError,
    FrameRateError,
    ImuWindowError,
    InferenceError,
    InputError,
    ManifestError,
    ModelIntegrityError,
    NonFiniteInputError,
    StateError,
    TimestampError,
)

__version__ = "0.1.0"

_LAZY = {
    "Odometer": ".odometer",
    "StepResult": ".odometer",
    "OdometerOptions": ".odometer",
    "Manifest": ".manifest",
    "CameraModel": ".camera",
    "StereoDepthSource": ".stereo",
    "StepStatus": ".health",
}

__all__ = [
    "CalibrationError",
    "CameraMismatchError",
    "DataFormatError",
    "DbvioRuntimeError",
    "FrameRateError",
    "ImuWindowError",
    "InferenceError",
    "InputError",
    "ManifestError",
    "ModelIntegrityError",
    "NonFiniteInputError",
    "StateError",
    "TimestampError",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
