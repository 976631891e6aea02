"""``ModelConfig.rgb_frame_norm``: the RGB encoder standardises each frame of its pair, in the graph."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_runtime import Odometer, OdometerOptions  # noqa: E402
from dbvio_runtime.errors import InputError  # noqa: E402
from dbvio_train.model.encoders import FRAME_NORM_STD, FlowNetEncoder, standardise_frames  # noqa: E402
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


def test_a_model_with_frame_norm_exports_and_the_runtime_matches_torch(tmp_path_factory):
    model, root = exported_tiny(tmp_path_factory.mktemp("fnorm"), name="frame_norm", rgb_frame_norm=True)
    assert model.rgb_encoder.frame_norm
    stream = make_stream(21, seed=6)
    odo = Odometer.from_dir(root, options=OdometerOptions(threads=1))
    res = run_odometer(odo, stream, np.eye(3))
    ref = torch_reference_poses(model, stream, np.eye(3), R_BC)
    got = np.array([np.concatenate([r.rotvec, r.trans]) for r in res[1:]])
    assert np.abs(got - ref).max() <= 1e-4
