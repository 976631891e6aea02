"""Depth degradation: the default is bit-identical, each degradation has the configured statistics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbvio_runtime.errors import InputError
from dbvio_train.data.synthetic import make_sequence
from dbvio_train.data.synthetic.depth_degrade import DepthDegradation, degrade_depth, sequence_depth_scale


def _depth(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(1.0, 60.0, (h, w)).astype(np.float32)
    d[:5, :7] = 0.0  # existing holes
    d[10, 10] = np.nan
    return d


def test_default_make_sequence_depth_is_bit_identical():
    plain = make_sequence("car", seconds=0.3, height=16, width=32, seed=3)
    ident = make_sequence("car", seconds=0.3, height=16, width=32, seed=3, depth_degradation=DepthDegradation())
    for i in (0, 2):
        a, b = plain.load_depth(i), ident.load_depth(i)
        assert a.dtype == b.dtype == np.float32 and a.tobytes() == b.tobytes()
    assert plain.depth_scale == ident.depth_scale == 1.0


def test_identity_function_returns_input_bits():
    d = _depth()
    out = degrade_depth(d, DepthDegradation(), seed=1, frame_index=0)
    assert out.tobytes() == d.tobytes()


def test_make_sequence_degraded_is_deterministic_and_scaled():
    deg = DepthDegradation(relative_scale_range=(0.5, 2.0), noise_sigma=0.05, hole_fraction=0.1)
    a = make_sequence("car", seconds=0.2, height=16, width=32, seed=4, depth_degradation=deg)
    b = make_sequence("car", seconds=0.2, height=16, width=32, seed=4, depth_degradation=deg)
    plain = make_sequence("car", seconds=0.2, height=16, width=32, seed=4)
    assert a.load_depth(1).tobytes() == b.load_depth(1).tobytes()
    assert a.load_rgb(1).tobytes() == plain.load_rgb(1).tobytes()  # RGB untouched
    d, ref = a.load_depth(1), plain.load_depth(1)
    both = (d > 0) & (ref > 0)
    ratio = np.median(d[both] / ref[both])
    assert abs(ratio / a.depth_scale - 1) < 0.03 and 0.5 <= a.depth_scale <= 2.0


def test_relative_scale_per_sequence_log_uniform():
    deg = DepthDegradation(relative_scale_range=(0.25, 4.0))
    s = np.array([sequence_depth_scale(deg, seed) for seed in range(4000)])
    assert s.min() >= 0.25 and s.max() <= 4.0
    u = (np.log(s) - np.log(0.25)) / (np.log(4.0) - np.log(0.25))  # uniform on [0, 1] if log-uniform
    assert abs(u.mean() - 0.5) < 0.02 and abs(u.std() - np.sqrt(1 / 12)) < 0.02
    d = _depth()
    o0, o1 = degrade_depth(d, deg, 7, 0), degrade_depth(d, deg, 7, 5)
    valid = np.isfinite(d) & (d > 0)
    k = sequence_depth_scale(deg, 7)
    np.testing.assert_allclose(o0[valid], d[valid] * k, rtol=1e-6)  # scale only: one factor, all frames
    np.testing.assert_array_equal(o0, o1)


def test_noise_log_std_matches_sigma():
    d = _depth(200, 200)
    out = degrade_depth(d, DepthDegradation(noise_sigma=0.1), seed=2, frame_index=3)
    valid = np.isfinite(d) & (d > 0)
    r = np.log(out[valid] / d[valid])
    assert abs(r.std() - 0.1) < 0.003 and abs(r.mean()) < 0.002
    assert not np.array_equal(out, degrade_depth(d, DepthDegradation(noise_sigma=0.1), seed=2, frame_index=4))


@settings(max_examples=25, deadline=None)
@given(frac=st.floats(0.001, 0.9), blob=st.sampled_from([0.0, 1.5, 4.0]), seed=st.integers(0, 2**31))
def test_hole_fraction_exact_and_existing_holes_kept(frac, blob, seed):
    d = _depth(40, 50, seed=seed % 7)
    valid = np.isfinite(d) & (d > 0)
    out = degrade_depth(d, DepthDegradation(hole_fraction=frac, hole_blob_px=blob), seed=seed, frame_index=1)
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    assert np.all(out[~valid] == 0)
    new_holes = np.count_nonzero(valid & (out == 0))
    assert new_holes == round(frac * np.count_nonzero(valid))
    kept = valid & (out > 0)
    np.testing.assert_array_equal(out[kept], d[kept])  # holes only: no other change


def test_blob_holes_are_clustered():
    d = np.full((120, 160), 10.0, np.float32)

    def neighbour_hole_rate(blob):
        out = degrade_depth(d, DepthDegradation(hole_fraction=0.2, hole_blob_px=blob), seed=0, frame_index=0)
        h = out == 0
        return np.count_nonzero(h[:, 1:] & h[:, :-1]) / np.count_nonzero(h[:, 1:])

    # independent pixels: a hole's right neighbour is a hole ~20% of the time; blobs: most of the time
    assert abs(neighbour_hole_rate(0.0) - 0.2) < 0.03
    assert neighbour_hole_rate(4.0) > 0.8


def test_max_range_turns_far_depth_into_holes():
    d = _depth()
    out = degrade_depth(d, DepthDegradation(max_range_m=30.0), seed=0, frame_index=0)
    valid = np.isfinite(d) & (d > 0)
    assert np.all(out[valid & (d > 30)] == 0)
    np.testing.assert_array_equal(out[valid & (d <= 30)], d[valid & (d <= 30)])


@pytest.mark.parametrize("kw", [dict(relative_scale_range=(0.0, 1.0)), dict(relative_scale_range=(2.0, 1.0)),
                                dict(noise_sigma=-0.1), dict(hole_fraction=1.0), dict(hole_blob_px=-1.0),
                                dict(max_range_m=0.0)])
def test_invalid_configs_rejected(kw):
    with pytest.raises(InputError):
        DepthDegradation(**kw)
