"""Per-step diagnostics (dbvio_train.eval.per_step) on trajectories whose answers are known."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbvio_runtime.errors import InputError
from dbvio_train.eval import per_step


def _drive(n: int = 50, seed: int = 0) -> np.ndarray:
    """A drive with varying speed and yaw rate: camera-to-world poses (n, 4, 4)."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec([0.0, rng.uniform(-0.05, 0.05), 0.0]).as_matrix()
        step[:3, 3] = [0.0, 0.0, rng.uniform(0.2, 1.5)]
        T[i] = T[i - 1] @ step
    return T


def _scaled(T: np.ndarray, scale: float) -> np.ndarray:
    """The same rotations, every relative step's translation times ``scale``."""
    out = T.copy()
    for i in range(1, len(T)):
        rel = np.linalg.inv(T[i - 1]) @ T[i]
        rel[:3, 3] *= scale
        out[i] = out[i - 1] @ rel
    return out


def test_an_exact_estimate_and_a_half_speed_one():
    gt = {"a": _drive(seed=1), "b": _drive(seed=2)}
    exact = per_step.translation_per_step(gt, gt)
    assert exact["median_error_m"] == pytest.approx(0, abs=1e-9)
    assert exact["path_ratio"] == pytest.approx(1) and exact["speed_correlation"] == pytest.approx(1)
    assert per_step.rotation_per_step(gt, gt)["median_deg"] == pytest.approx(0, abs=1e-6)
    half = per_step.translation_per_step(gt, {k: _scaled(T, 0.5) for k, T in gt.items()})
    steps = np.concatenate([per_step.step_lengths_m(T) for T in gt.values()])
    assert half["path_ratio"] == pytest.approx(0.5) and half["speed_correlation"] == pytest.approx(1)
    assert half["median_error_m"] == pytest.approx(np.median(0.5 * steps))
    assert half["steps"] == steps.size == 98


def test_a_typical_speed_has_no_correlation_and_the_references_are_the_true_steps():
    gt = {"a": _drive(seed=3)}
    steps = per_step.step_lengths_m(gt["a"])
    typical = np.tile(np.eye(4), (len(steps) + 1, 1, 1))
    typical[:, 2, 3] = np.arange(len(steps) + 1) * steps.mean()  # straight on at the mean speed
    tr = per_step.translation_per_step(gt, {"a": typical})
    assert tr["speed_correlation"] is None and tr["path_ratio"] == pytest.approx(1)
    # never moving, to rounding (the runtime's identity steps composed): no correlation either, not noise's
    parked = np.repeat(gt["a"][:1], len(gt["a"]), axis=0)
    parked[:, :3, 3] += np.random.default_rng(0).normal(0, 1e-15, (len(parked), 3))
    assert per_step.translation_per_step(gt, {"a": parked})["speed_correlation"] is None
    ref = per_step.no_translation_reference(gt)
    assert ref["median_error_m"] == pytest.approx(np.median(steps)) and ref["path_ratio"] == 0
    rel = np.linalg.inv(gt["a"][:-1]) @ gt["a"][1:]
    angles = np.degrees(np.linalg.norm(Rotation.from_matrix(rel[:, :3, :3]).as_rotvec(), axis=1))
    assert per_step.no_rotation_reference(gt)["median_deg"] == pytest.approx(np.median(angles), abs=1e-6)
    with pytest.raises(InputError, match="no estimate for the sequences"):
        per_step.translation_per_step({"a": gt["a"], "b": gt["a"]}, {"a": gt["a"]})
    table = per_step.per_step_table({"rotation": per_step.no_rotation_reference(gt), "translation": ref},
                                    {"typical": {"rotation": per_step.rotation_per_step(gt, {"a": typical}),
                                                 "translation": tr}})
    assert "| typical |" in table and "| – |" in table
