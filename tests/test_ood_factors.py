"""benchmarks/ood_factors.py's variants: a neutral imaging chain with one factor of an OOD draw put back at a time."""

from __future__ import annotations

import dataclasses

import numpy as np

from benchmarks.ood_factors import FACTORS, neutral_imaging, variants
from dbvio_runtime.camera import CameraModel
from dbvio_train.data.synthetic.image_formation import DISPLAY_GAMMA, sample_camera_and_imaging


def test_each_variant_is_the_neutral_chain_with_exactly_its_factor_from_the_draw():
    virtual = CameraModel(128, 64, 60.0, 60.0, 63.5, 31.5)
    drawn = sample_camera_and_imaging(np.random.default_rng(4), virtual, "ood")
    v = variants(drawn, virtual)
    assert list(v) == ["neutral", *FACTORS, "all"] and v["all"] is drawn
    neutral = v["neutral"]
    assert neutral == neutral_imaging(drawn, virtual)
    assert (neutral.sensor.width, neutral.sensor.fx, neutral.sensor.distortion) == (128, 60.0, "none")
    assert (neutral.exposure_s, neutral.read_noise_e, neutral.jpeg_quality, neutral.readout_s, neutral.gamma) == \
        (0.0, 0.0, 0, 0.0, DISPLAY_GAMMA)
    assert neutral.seed == drawn.seed  # the same noise draws where a factor adds noise
    names = [f.name for f in dataclasses.fields(drawn) if f.name not in ("family",)]
    covered = set()
    for factor, fields in FACTORS.items():
        p = v[factor]
        for n in names:
            want = getattr(drawn, n) if n in fields else getattr(neutral, n)
            assert getattr(p, n) == want, (factor, n)
        covered |= set(fields)
        # the OOD draw differs from neutral in this factor (so each row changes something)
        assert any(getattr(drawn, f) != getattr(neutral, f) for f in fields), factor
    assert covered == set(names) - {"seed"}  # every field of the chain belongs to one factor


def test_a_subset_of_rows_and_an_unknown_row():
    import pytest

    virtual = CameraModel(128, 64, 60.0, 60.0, 63.5, 31.5)
    drawn = sample_camera_and_imaging(np.random.default_rng(1), virtual, "ood")
    assert list(variants(drawn, virtual, ("gamma", "all"))) == ["gamma", "all"]
    with pytest.raises(ValueError, match="unknown rows"):
        variants(drawn, virtual, ("sharpness",))


def test_a_recorded_demo_plan_carries_its_depth_sources_rig_and_its_sequences():
    """``benchmarks.partial_view.recorded_plan``: what both re-render scripts rebuild a demo's sequences from."""
    from benchmarks.partial_view import recorded_plan

    stereo, specs = recorded_plan({"preset": "car", "depth_source": "stereo", "world": {"name": "default"}})
    assert stereo.stereo_baseline_m == 0.54 and {"test_car_s1001", "test_kitti_replay_s2002"} <= set(specs)
    mono, _ = recorded_plan({"preset": "car", "depth_source": "mono", "world": {"name": "wide", "without": []}})
    assert mono.stereo_baseline_m is None  # the wide world's mono-like depth renders no right camera
    # a demo run with --seed 1 records it; its held-out sequences are another draw, and are found
    _, seeded = recorded_plan({"preset": "car", "depth_source": "stereo", "world": {"name": "default"}, "seed": 1})
    assert {"test_car_s1002", "test_kitti_replay_s2003"} <= set(seeded) and "test_car_s1001" not in seeded
    assert seeded["test_car_s1002"]["seed"] == 1002
