"""Pre-processing (the definition training and the runtime share): its fast forms equal the definitions bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime.errors import InputError
from dbvio_runtime.preprocess import (
    RGB_OFFSET, RGB_SCALE, DepthNormalisation, preprocess_depth, preprocess_rgb,
)


def _inverse_by_definition(d: np.ndarray, norm: DepthNormalisation) -> np.ndarray:
    """``d_min / clip(d, d_min, d_max)`` on the valid (finite, > 0) pixels, 0 elsewhere, pixel by pixel."""
    d = d.astype(np.float32)
    valid = np.isfinite(d) & (d > 0)
    out = np.zeros(d.shape, np.float32)
    out[valid] = np.float32(norm.min_depth_m) / np.clip(d[valid], norm.min_depth_m, norm.max_depth_m)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inverse_depth_equals_its_definition_on_every_kind_of_hole(seed):
    rng = np.random.default_rng(seed)
    norm = DepthNormalisation(min_depth_m=0.5 + seed, max_depth_m=80.0)
    d = rng.uniform(-5.0, 120.0, (61, 93)).astype(np.float32)  # below d_min, inside, above d_max, negative
    holes = rng.random(d.shape)
    d[holes < 0.05] = 0.0
    d[(holes >= 0.05) & (holes < 0.08)] = np.nan
    d[(holes >= 0.08) & (holes < 0.10)] = np.inf
    d[(holes >= 0.10) & (holes < 0.11)] = -np.inf
    d[0, :4] = [norm.min_depth_m, norm.max_depth_m, np.float32(1e-30), np.float32(3e38)]
    got = norm.inverse(d)
    assert got.dtype == np.float32 and got.shape == d.shape
    np.testing.assert_array_equal(got, _inverse_by_definition(d, norm))
    assert np.all((got >= 0) & (got <= 1)) and got[0, 0] == 1.0 and np.all(got[~(np.isfinite(d) & (d > 0))] == 0)
    # float64 input: the same float32 arithmetic
    np.testing.assert_array_equal(norm.inverse(d.astype(np.float64)), got)


@pytest.mark.parametrize("shape", [(48, 96), (72, 144), (37, 101)])  # the model's size, 1.5x, an odd size
def test_rgb_input_equals_its_definition(shape):
    import cv2

    rng = np.random.default_rng(shape[0])
    frame = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    got = preprocess_rgb(frame, 48, 96)
    a = frame if shape == (48, 96) else cv2.resize(frame, (96, 48), interpolation=cv2.INTER_AREA)
    ref = a.astype(np.float32)
    ref *= np.float32(RGB_SCALE)
    ref += np.float32(RGB_OFFSET)
    assert got.dtype == np.float32 and got.shape == (3, 48, 96) and got.flags.c_contiguous
    np.testing.assert_array_equal(got, ref.transpose(2, 0, 1))
    assert got.min() >= -0.5 and got.max() <= 0.5


def test_depth_input_is_the_resized_inverse_and_bad_input_is_refused():
    import cv2

    norm = DepthNormalisation()
    d = np.random.default_rng(5).uniform(0.1, 150.0, (72, 144)).astype(np.float32)
    d[10:20, 30:40] = 0.0
    got = preprocess_depth(d, 48, 96, norm)
    ref = cv2.resize(_inverse_by_definition(d, norm), (96, 48), interpolation=cv2.INTER_AREA)[None]
    assert got.shape == (1, 48, 96) and got.flags.c_contiguous
    np.testing.assert_array_equal(got, ref)
    with pytest.raises(InputError, match="float depth map"):
        preprocess_depth(d.astype(np.int32), 48, 96, norm)
    with pytest.raises(InputError, match="uint8"):
        preprocess_rgb(np.zeros((48, 96, 3), np.float32), 48, 96)
