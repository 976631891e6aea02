"""The graphs' inputs from a validated step, and the step's outputs read back (pure functions).

Each ``prepare_*`` returns a frozen value whose ``feeds`` are the graph inputs it makes and whose
other fields are what the commit keeps (the new pre-processed frame, the AGE result, ...).  The
:class:`~dbvio_runtime.schedule.GraphRunner` calls each in the worker of the graph that reads it
(RGB and depth pre-processing, AGE overlap the other encoder) and hands the values back by graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
from numpy.typing import NDArray

from .errors import InferenceError
from .health import StepStatus, depth_coverage, image_status
from .imu import AgeWindow, age_relative_rotation, integrate_attitude
from .preprocess import preprocess_depth, preprocess_rgb

if TYPE_CHECKING:
    from .manifest import Manifest
    from .options import OdometerOptions

__all__ = ["AgeInput", "DepthInput", "GraphOutputs", "RgbInput", "coverage_status", "depth_input",
           "prepare_age", "prepare_depth", "prepare_rgb", "read_outputs"]


@dataclass(frozen=True)
class RgbInput:
    rgb: NDArray[np.float32]  #: (3, h, w) this frame, pre-processed
    status: StepStatus  #: its image flags
    feeds: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DepthInput:
    depth: NDArray[np.float32] | None  #: (1, h, w) this frame's depth input (None: model without DGF)
    coverage: float | None  #: valid-depth fraction (None: no depth)
    feeds: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AgeInput:
    age: AgeWindow  #: AGE over the window (``R_end``: the attitude to carry)
    feeds: dict[str, Any] = field(default_factory=dict)


def prepare_rgb(frame: NDArray[np.uint8], prev_rgb: NDArray[np.float32] | None, manifest: Manifest,
                opts: OdometerOptions) -> RgbInput:
    """``rgb_pair`` (1, 6, h, w) from the previous and this frame (none on a stream's first frame)."""
    rgb = preprocess_rgb(frame, manifest.input_height, manifest.input_width)
    feeds = {} if prev_rgb is None else {"rgb_pair": np.concatenate([prev_rgb, rgb], axis=0)[None]}
    return RgbInput(rgb, image_status(rgb, opts), feeds)


def depth_input(frame: NDArray[np.uint8], depth_m: NDArray[np.float32] | None, manifest: Manifest,
                depth_source: Callable[..., NDArray[np.float32]] | None) -> NDArray[np.float32] | None:
    """Network depth input from a validated map, else from the depth source (None: model without DGF)."""
    if not manifest.depth_required:
        return None
    h, w, norm = manifest.input_height, manifest.input_width, manifest.depth_normalisation
    if depth_m is not None:
        return preprocess_depth(depth_m, h, w, norm)
    assert depth_source is not None  # inputs.check_depth refused the call otherwise
    return depth_source(frame, h, w, norm)


def prepare_depth(frame: NDArray[np.uint8], depth_m: NDArray[np.float32] | None,
                  prev_depth: NDArray[np.float32] | None, manifest: Manifest,
                  depth_source: Callable[..., NDArray[np.float32]] | None) -> DepthInput:
    """``depth_pair`` (1, 2, h, w) and the coverage of the given map, else of the network input."""
    d = depth_input(frame, depth_m, manifest, depth_source)
    if depth_m is not None:
        cov: float | None = depth_coverage(depth_m)
    elif d is not None:
        cov = float(np.count_nonzero(d > 0) / d.size)
    else:
        cov = None
    feeds = {} if d is None or prev_depth is None else {"depth_pair": np.concatenate([prev_depth, d], axis=0)[None]}
    return DepthInput(d, cov, feeds)


def prepare_age(window: NDArray[np.float64], attitude: NDArray[np.float64], R_bc: NDArray[np.float64]) -> AgeInput:
    """``imu_phi`` (1, k+1, 9) and ``rot_prior`` (1, 3): AGE over the window from the carried attitude."""
    age = integrate_attitude(attitude, window[:, 1:4], window[:, 0], R_bc)
    raw = window[:, 1:7].astype(np.float32)
    return AgeInput(age, {"imu_phi": np.concatenate([raw, age.phi.astype(np.float32)], axis=1)[None],
                          "rot_prior": age_relative_rotation(age.phi).astype(np.float32)[None]})


def coverage_status(coverage: float | None, opts: OdometerOptions) -> StepStatus:
    if coverage is not None and coverage < opts.min_depth_coverage:
        return StepStatus.LOW_DEPTH_COVERAGE
    return StepStatus.OK


@dataclass(frozen=True)
class GraphOutputs:
    """What a step's graphs produced: ``pose_vec`` = [rotvec, trans] (6,), the next recurrent
    state, and the log-variances (None: model without uncertainty heads)."""

    pose_vec: NDArray[np.float64]
    hidden: dict[str, NDArray[np.float32]]
    logvar: NDArray[np.float64] | None


def read_outputs(env: dict[str, Any], manifest: Manifest) -> GraphOutputs:
    """The step's outputs from the runner's environment; ``InferenceError`` on NaN/Inf."""
    flat = lambda names: np.concatenate([np.asarray(env[n], dtype=np.float64).reshape(-1) for n in names])  # noqa: E731
    pose_vec = flat(manifest.pose_outputs)
    hidden = {s.input: env[s.output] for s in manifest.states}
    if not np.all(np.isfinite(pose_vec)) or not all(np.all(np.isfinite(h)) for h in hidden.values()):
        raise InferenceError("the model produced NaN/Inf; step rejected, state unchanged")
    logvar = flat(manifest.logvar_outputs) if manifest.logvar_outputs else None
    if logvar is not None and not np.all(np.isfinite(logvar)):
        raise InferenceError("the model produced a NaN/Inf log-variance; step rejected, state unchanged")
    return GraphOutputs(pose_vec, hidden, logvar)
