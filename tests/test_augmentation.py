"""The training windows' photometric augmentation (``data.windows.apply_photometric``): gains, bias and
sensor noise, one torch definition for the float items and the device-finished ``raw_frames`` items."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_runtime.errors import InputError  # noqa: E402
from dbvio_train.data.synthetic import make_sequence  # noqa: E402
from dbvio_train.data.synthetic.image_formation import DISPLAY_GAMMA, sensor_noise  # noqa: E402
from dbvio_train.data.windows import (  # noqa: E402
    AUG_TAIL, Augmentation, VioWindowDataset, apply_photometric, finish_on_device, unpack_aug,
)


def _one(per_e: float, read_out: float, seed: int, value: float, shape=(1, 1, 3, 64, 64)) -> torch.Tensor:
    rgb = torch.full(shape, value - 0.5)
    one = torch.ones(1)
    return apply_photometric(rgb, torch.ones(1, shape[1]), 0 * one, per_e * one, read_out * one,
                             torch.tensor([float(seed)]))


@pytest.mark.parametrize("display", [0.2, 0.5, 0.8])
def test_the_noise_has_the_sensor_models_variance(display):
    """At one grey level, the augmentation's spread in linear light matches image_formation.sensor_noise's
    (Poisson shot + Gaussian read noise) for the same sensor."""
    full_well_e, read_noise_e, gain = 4000.0, 5.0, 3.0
    per_e = gain / full_well_e
    out = _one(per_e, read_noise_e * per_e, 11, display) + 0.5
    lin_aug = out.double() ** DISPLAY_GAMMA
    lin = np.full((3, 64, 64), display ** DISPLAY_GAMMA, np.float32)
    ref = sensor_noise(lin, np.random.default_rng(0), full_well_e, read_noise_e, gain)
    assert float(lin_aug.mean()) == pytest.approx(float(ref.mean()), rel=0.01)
    assert float(lin_aug.std()) == pytest.approx(float(ref.std()), rel=0.05)


def test_noise_is_per_window_seeded_and_off_leaves_the_frames_clean():
    a, b, c = _one(1e-3, 5e-3, 7, 0.4), _one(1e-3, 5e-3, 7, 0.4), _one(1e-3, 5e-3, 8, 0.4)
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.testing.assert_close(_one(0.0, 0.0, 7, 0.4), torch.full_like(a, 0.4 - 0.5), rtol=0, atol=1e-7)  # no noise
    with pytest.raises(InputError, match="fraction"):
        Augmentation(sensor_noise=1.5)
    with pytest.raises(InputError, match="values"):
        unpack_aug(torch.zeros(2, 5), 4)


def test_sensor_noise_reaches_a_fraction_of_the_windows_alike_in_both_item_paths():
    seq = make_sequence("car", seconds=2.0, height=16, width=32, seed=4)
    kw = dict(seq_len=4, k=10, height=16, width=32, use_depth=False, augment=Augmentation(sensor_noise=0.5))
    float_items = VioWindowDataset([seq], **kw)
    raw_items = VioWindowDataset([seq], raw_frames=True, **kw)
    clean = VioWindowDataset([seq], seq_len=4, k=10, height=16, width=32, use_depth=False)
    noisy = 0
    for i in range(len(float_items)):
        torch.manual_seed(100 + i)
        a = float_items[i]
        torch.manual_seed(100 + i)
        b = raw_items[i]
        assert b["aug"].shape == (4 + AUG_TAIL,)
        got = finish_on_device(torch.utils.data.default_collate([b]))
        torch.testing.assert_close(got["rgb"][0], a["rgb"], rtol=0, atol=0)
        per_e = float(b["aug"][5])
        noisy += per_e > 0
        if per_e > 0:  # the training family's sensors: gain 1-4 over a 3 000-20 000 e- full well
            assert 1.0 / 20000 <= per_e <= 4.0 / 3000
            # noise, not just a gain: the residual after the best per-frame gain is far above float rounding
            ref = clean[i]["rgb"] + 0.5
            x = a["rgb"] + 0.5
            k = (x * ref).sum(dim=(1, 2, 3), keepdim=True) / (ref * ref).sum(dim=(1, 2, 3), keepdim=True)
            assert float((x - k * ref).abs().mean()) > 1e-3
    assert 0 < noisy < len(float_items)
