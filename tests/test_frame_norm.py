"""The RGB encoder's in-graph photometric normalisation of its pair: ``ModelConfig.rgb_frame_norm``
(standardise each frame) and ``ModelConfig.rgb_gain_match`` (match the two frames' exposure)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_runtime import Odometer, OdometerOptions  # noqa: E402
from dbvio_runtime.errors import InputError  # noqa: E402
from dbvio_train.model.config import ModelConfig  # noqa: E402
from dbvio_train.model.encoders import (  # noqa: E402
    FRAME_NORM_STD, FlowNetEncoder, match_pair_gain, standardise_frames,
)
from runtime_streams import R_BC, exported_tiny, make_stream, run_odometer, torch_reference_poses  # noqa: E402


def test_each_frame_is_standardised_and_an_exposure_change_between_frames_is_gone():
    g = torch.Generator().manual_seed(0)
    pair = torch.rand(2, 6, 16, 24, generator=g) - 0.5
    y = standardise_frames(pair, 2).unflatten(1, (2, 3))
    assert torch.allclose(y.mean(dim=(2, 3, 4)), torch.zeros(2, 2), atol=1e-6)
    assert torch.allclose(y.std(dim=(2, 3, 4), correction=0), torch.full((2, 2), FRAME_NORM_STD), rtol=1e-3)
    exposed = pair.clone()
    exposed[:, 3:] = (exposed[:, 3:] + 0.5) * 1.35 - 0.5 + 0.04  # the second frame 35 % brighter and offset
    assert torch.allclose(standardise_frames(exposed, 2), standardise_frames(pair, 2), atol=1e-5)
    flat = torch.zeros(1, 6, 8, 8)
    assert torch.equal(standardise_frames(flat, 2), flat)  # no spread: zeros, not NaN
    enc = FlowNetEncoder(6, 0.125, frame_norm=True).eval()
    with torch.no_grad():
        assert torch.allclose(enc(exposed), enc(pair), atol=1e-5)
        assert not torch.allclose(FlowNetEncoder(6, 0.125).eval()(exposed), FlowNetEncoder(6, 0.125).eval()(pair))
    with pytest.raises(InputError, match="pair"):
        FlowNetEncoder(3, 0.125, frame_norm=True)


@pytest.mark.parametrize("switch, attr, seed", [("rgb_frame_norm", "frame_norm", 6), ("rgb_gain_match", "gain_match", 7)])
def test_a_model_with_the_photometric_step_exports_and_the_runtime_matches_torch(tmp_path_factory, switch, attr, seed):
    model, root = exported_tiny(tmp_path_factory.mktemp(attr), name=attr, **{switch: True})
    assert getattr(model.rgb_encoder, attr)
    stream = make_stream(21, seed=seed)
    odo = Odometer.from_dir(root, options=OdometerOptions(threads=1))
    res = run_odometer(odo, stream, np.eye(3))
    ref = torch_reference_poses(model, stream, np.eye(3), R_BC)
    got = np.array([np.concatenate([r.rotvec, r.trans]) for r in res[1:]])
    assert np.abs(got - ref).max() <= 1e-4


def _gained(pair: torch.Tensor, g1: float, g2: float) -> torch.Tensor:
    """``pair`` (``x / 255 - 0.5``) with each frame's intensities multiplied by its gain."""
    out = pair.clone()
    out[:, :3] = (pair[:, :3] + 0.5) * g1 - 0.5
    out[:, 3:] = (pair[:, 3:] + 0.5) * g2 - 0.5
    return out


def test_gain_match_equalises_the_frames_and_a_gain_between_them_becomes_a_common_one():
    g = torch.Generator().manual_seed(1)
    pair = torch.rand(3, 6, 16, 24, generator=g) * 0.8 - 0.45
    y = match_pair_gain(pair, 2).unflatten(1, (2, 3)) + 0.5
    means = y.mean(dim=(2, 3, 4))
    assert torch.allclose(means[:, 0], means[:, 1], rtol=1e-5)
    # the pair's level is the frames' geometric mean: kept, not normalised away
    raw = (pair + 0.5).unflatten(1, (2, 3)).mean(dim=(2, 3, 4))
    assert torch.allclose(means[:, 0], raw.prod(dim=1).sqrt(), rtol=1e-5)
    # the second frame 25 % brighter: the matched pair is the original's at the common gain sqrt(1.25)
    assert torch.allclose(match_pair_gain(_gained(pair, 1.0, 1.25)),
                          match_pair_gain(_gained(pair, 1.25 ** 0.5, 1.25 ** 0.5)), atol=1e-6)
    # the same gain on both frames passes through unchanged
    assert torch.allclose(match_pair_gain(_gained(pair, 0.7, 0.7)), _gained(match_pair_gain(pair), 0.7, 0.7), atol=1e-6)
    # a low-contrast, noisy pair 5 % apart: each frame is scaled by about 1.05 ** -+0.5, so its noise is
    # scaled by that too, where standardising the frame multiplies it by FRAME_NORM_STD / its spread (~25x)
    flat = 0.01 * torch.randn(1, 6, 16, 24, generator=g)
    dim = _gained(flat, 1.0, 1.05)
    ratio = (match_pair_gain(dim) + 0.5) / (dim + 0.5)
    assert torch.allclose(ratio[:, :3], torch.full_like(ratio[:, :3], 1.05 ** 0.5), rtol=1e-3)
    assert torch.allclose(ratio[:, 3:], torch.full_like(ratio[:, 3:], 1.05 ** -0.5), rtol=1e-3)
    assert standardise_frames(dim, 2)[:, :3].std() / dim[:, :3].std() > 20
    black = torch.full((1, 6, 8, 8), -0.5)
    assert torch.equal(match_pair_gain(black), black)  # no light: unchanged, not NaN
    enc = FlowNetEncoder(6, 0.125, gain_match=True).eval()
    with torch.no_grad():
        assert torch.allclose(enc(_gained(pair, 1.0, 1.25)), enc(_gained(pair, 1.25 ** 0.5, 1.25 ** 0.5)), atol=1e-5)
    with pytest.raises(InputError, match="pair"):
        FlowNetEncoder(3, 0.125, gain_match=True)
    with pytest.raises(InputError, match="alternatives"):
        FlowNetEncoder(6, 0.125, frame_norm=True, gain_match=True)
    with pytest.raises(InputError, match="alternatives"):
        ModelConfig(rgb_frame_norm=True, rgb_gain_match=True)
