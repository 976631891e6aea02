"""FlowNet encoders (shapes, FlowNetS-BN key loading) and the inertial encoder's fixed input scale."""

from __future__ import annotations

import math

import pytest
import torch

from dbvio_runtime.errors import InputError
from dbvio_train.model import FlowNetEncoder, InertialEncoder, load_flownet_state_dict

#: FlowNetS-BN contracting layers as the public checkpoint names them: (name, in, out, kernel)
FLOWNETS_BN = [("conv1", 6, 64, 7), ("conv2", 64, 128, 5), ("conv3", 128, 256, 5), ("conv3_1", 256, 256, 3),
               ("conv4", 256, 512, 3), ("conv4_1", 512, 512, 3), ("conv5", 512, 512, 3), ("conv5_1", 512, 512, 3),
               ("conv6", 512, 1024, 3)]


def flownets_bn_checkpoint(prefix: str = "") -> dict:
    """A state dict with the public FlowNetS-BN checkpoint's key names and shapes (random values)."""
    g = torch.Generator().manual_seed(0)
    sd = {}
    for name, cin, cout, k in FLOWNETS_BN + [("conv6_1", 1024, 1024, 3)]:
        sd[f"{prefix}{name}.0.weight"] = torch.randn(cout, cin, k, k, generator=g)
        sd[f"{prefix}{name}.1.weight"] = torch.rand(cout, generator=g)
        sd[f"{prefix}{name}.1.bias"] = torch.randn(cout, generator=g)
        sd[f"{prefix}{name}.1.running_mean"] = torch.randn(cout, generator=g)
        sd[f"{prefix}{name}.1.running_var"] = torch.rand(cout, generator=g) + 0.5
        sd[f"{prefix}{name}.1.num_batches_tracked"] = torch.tensor(1000)
    sd[f"{prefix}predict_flow6.weight"] = torch.randn(2, 1024, 3, 3, generator=g)
    sd[f"{prefix}deconv5.0.weight"] = torch.randn(1024, 512, 4, 4, generator=g)
    return {"arch": "flownets_bn", "state_dict": sd}


@pytest.mark.parametrize("hw", [(32, 64), (64, 128), (37, 70)])
def test_encoder_output_is_the_stride_64_map(hw):
    enc = FlowNetEncoder(6, 0.125).eval()
    out = enc(torch.zeros(1, 6, *hw))
    assert out.shape[1] == enc.out_channels == 128
    assert tuple(out.shape[2:]) == FlowNetEncoder.output_hw(*hw) == (math.ceil(hw[0] / 64), math.ceil(hw[1] / 64))


def test_paper_encoder_feature_map_is_1024_x_4_x_8():
    assert FlowNetEncoder(6, 1.0).out_channels == 1024
    assert FlowNetEncoder.output_hw(256, 512) == (4, 8)


@pytest.mark.parametrize("prefix", ["", "module."])
def test_load_flownets_bn_checkpoint_by_key_name(prefix):
    ckpt = flownets_bn_checkpoint(prefix)
    enc = FlowNetEncoder(6, 1.0)
    loaded = load_flownet_state_dict(enc, ckpt)
    assert "conv1.0.weight" in loaded and "conv6.1.running_var" in loaded
    assert not any(k.startswith(("conv6_1", "deconv", "predict")) for k in loaded)
    sd = enc.state_dict()
    for name, *_ in FLOWNETS_BN:
        for leaf in ("0.weight", "1.weight", "1.bias", "1.running_mean", "1.running_var"):
            torch.testing.assert_close(sd[f"{name}.{leaf}"], ckpt["state_dict"][f"{prefix}{name}.{leaf}"])


def test_depth_encoder_gets_frame_averaged_first_layer():
    ckpt = flownets_bn_checkpoint()
    enc = FlowNetEncoder(2, 1.0)
    load_flownet_state_dict(enc, ckpt["state_dict"])
    w = ckpt["state_dict"]["conv1.0.weight"]
    torch.testing.assert_close(enc.conv1[0].weight[:, 0], w[:, :3].mean(1))
    torch.testing.assert_close(enc.conv1[0].weight[:, 1], w[:, 3:].mean(1))
    torch.testing.assert_close(enc.conv2[0].weight, ckpt["state_dict"]["conv2.0.weight"])
    fresh = FlowNetEncoder(2, 1.0)
    before = fresh.conv1[0].weight.clone()
    loaded = load_flownet_state_dict(fresh, ckpt, adapt_first_layer=False)
    assert "conv1.0.weight" not in loaded
    torch.testing.assert_close(fresh.conv1[0].weight, before)


def test_load_rejects_width_mismatch_and_foreign_state_dicts():
    with pytest.raises(InputError, match="width_mult"):
        load_flownet_state_dict(FlowNetEncoder(6, 0.5), flownets_bn_checkpoint())
    with pytest.raises(InputError, match="no FlowNetS-BN keys"):
        load_flownet_state_dict(FlowNetEncoder(6, 0.125), {"fc.weight": torch.zeros(1)})


def test_inertial_input_scale_is_a_fixed_buffer_in_raw_units():
    enc = InertialEncoder(9, 11, 16, width_mult=0.125).eval()
    assert "input_scale" not in dict(enc.named_parameters())
    scale = enc.input_scale
    torch.testing.assert_close(scale[:3], torch.ones(3))  # gyro rad/s as is
    torch.testing.assert_close(scale[3:6], torch.full((3,), 1 / 9.80665))  # acc in g
    torch.testing.assert_close(scale[6:], torch.full((3,), 1 / math.pi))  # phi in half turns
    # the first conv sees scaled input: a network fed scaled data with unit scale gives the same output
    x = torch.randn(4, 11, 9)
    ref = InertialEncoder(9, 11, 16, width_mult=0.125).eval()
    ref.load_state_dict(enc.state_dict())
    ref.input_scale.fill_(1.0)
    torch.testing.assert_close(enc(x), ref(x * scale))
    with pytest.raises(InputError, match="expected"):
        enc(torch.zeros(4, 10, 9))
    with pytest.raises(InputError, match="in_ch"):
        InertialEncoder(7, 11, 16)
