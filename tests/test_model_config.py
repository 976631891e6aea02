"""ModelConfig: presets, JSON round trip, validation."""

from __future__ import annotations

import json

import pytest

from dbvio_runtime.errors import InputError
from dbvio_train.model import ModelConfig


def test_paper_config_matches_the_paper_and_baselines():
    cfg = ModelConfig.paper()
    assert (cfg.height, cfg.width, cfg.width_mult) == (256, 512, 1.0)
    assert (cfg.visual_dim, cfg.imu_dim, cfg.hidden_size, cfg.lstm_layers) == (512, 256, 1024, 2)
    assert cfg.imu_samples == 11 and cfg.use_db and cfg.use_dgf and cfg.use_age


def test_small_config_is_small():
    cfg = ModelConfig.small()
    assert (cfg.height, cfg.width) == (64, 128) and cfg.width_mult <= 0.25 and cfg.hidden_size <= 128


@pytest.mark.parametrize("cfg", [ModelConfig.paper(), ModelConfig.small(), ModelConfig(use_db=False, use_age=False)])
def test_dict_round_trip_through_json(cfg):
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(d) == cfg


def test_from_dict_rejects_unknown_keys_and_bad_values():
    with pytest.raises(InputError, match="unknown keys"):
        ModelConfig.from_dict({**ModelConfig().to_dict(), "hiden_size": 3})
    with pytest.raises(InputError, match="multiple of cmf_dim"):
        ModelConfig(visual_dim=100, cmf_dim=32)
    with pytest.raises(InputError, match="cmf_heads"):
        ModelConfig(cmf_dim=32, cmf_heads=5)
    with pytest.raises(InputError, match="hidden_size"):
        ModelConfig(hidden_size=0)
    with pytest.raises(InputError, match="use_db"):
        ModelConfig(use_db=1)
    with pytest.raises(InputError, match="dropout"):
        ModelConfig(dropout=1.0)


def test_replace_validates_and_keeps_other_fields():
    cfg = ModelConfig.small().replace(use_dgf=False)
    assert not cfg.use_dgf and cfg.hidden_size == ModelConfig.small().hidden_size
