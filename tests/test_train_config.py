"""Training configs: the paper's setups load as documented; malformed files fail loudly."""

from pathlib import Path

import pytest

from dbvio_train.train.config import ConfigError, StageConfig, TrainConfig, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_kitti_config_is_the_papers_setup():
    cfg = load_config(CONFIGS / "kitti.toml")
    assert cfg.data.kind == "kitti"
    assert cfg.data.train_sequences == ("00", "01", "02", "04", "06", "08", "09")
    assert cfg.data.test_sequences == ("05", "07", "10")
    m = cfg.model_config()
    assert (m.height, m.width, m.imu_samples) == (256, 512, 11)
    assert cfg.batch_size == 16 and cfg.seq_len == 11 and cfg.device == "cuda"
    s1, s2 = cfg.stages
    assert (s1.decoder, s1.freeze_frontend) == ("single", False)
    assert (s2.decoder, s2.freeze_frontend, s2.use_age) == ("dual", True, True)
    for s in cfg.stages:  # Adam of the VS-VIO baseline
        assert s.alpha == 100.0 and s.weight_decay == 5e-6 and s.betas == (0.9, 0.999)
    # VS-VIO's train.py: 5e-4 for 40 epochs, 5e-5 for 40, 1e-6 for 20
    assert s1.lr_schedule == ((0, 5e-4), (40, 5e-5), (80, 1e-6)) and s1.epochs == 100
    assert [lr for _, lr in s2.lr_schedule] == [5e-4, 5e-5, 1e-6]
    assert (s1.lambda1, s1.lambda2) == (0.0, 0.0) and (s2.lambda1, s2.lambda2) == (0.2, 16.0)


def test_euroc_config_has_three_stages_and_the_papers_split():
    cfg = load_config(CONFIGS / "euroc.toml")
    assert set(cfg.data.test_sequences) == {"MH_03_medium", "V1_03_difficult", "V2_03_difficult"}
    assert len(cfg.data.train_sequences) == 8 and not set(cfg.data.train_sequences) & set(cfg.data.test_sequences)
    assert [(s.decoder, s.freeze_frontend, s.use_age) for s in cfg.stages] == [
        ("single", False, True), ("dual", True, False), ("dual", True, True)]
    assert all((s.lambda1, s.lambda2) == (0.2, 16.0) for s in cfg.stages[1:])


def test_synthetic_small_config_builds_the_small_model():
    cfg = load_config(CONFIGS / "synthetic_small.toml")
    assert cfg.data.kind == "synthetic" and cfg.model_config().height == 64
    assert [s.decoder for s in cfg.stages] == ["single", "dual"]


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


BASE = '[data]\nkind = "synthetic"\n[model]\npreset = "small"\n[[stages]]\nname = "a"\n'


@pytest.mark.parametrize(
    "text, words",
    [
        ("lerning_rate = 1\n" + BASE, ["lerning_rate"]),
        (BASE + "epocs = 3\n", ["stages[0]", "epocs"]),
        (BASE.replace('kind = "synthetic"', 'kind = "synthetic"\nrooot = "x"'), ["data", "rooot"]),
        (BASE.replace('preset = "small"', 'preset = "small"\nhiden_size = 3'), ["model", "hiden_size"]),
        (BASE + 'decoder = "triple"\n', ["decoder", "triple"]),
        (BASE + "lr_schedule = [[1, 1e-4]]\n", ["lr_schedule"]),
        (BASE.replace('preset = "small"', 'preset = "small"\nwidth = 3'), ["model", "64x3"]),
        (BASE.replace('"synthetic"', '"kitti"'), ["root"]),
        ('[data]\nkind = "synthetic"\n', ["stages"]),
        ("batch_size = [", ["invalid TOML"]),
        (BASE.replace('kind = "synthetic"', 'kind = "synthetic"\naugment_frame_gain = 1.5'), ["augment_frame_gain"]),
        (BASE.replace('kind = "synthetic"', 'kind = "synthetic"\naugment_sensor_noise = 1.5'), ["augment_sensor_noise"]),
    ],
)
def test_bad_configs_name_the_file_and_the_key(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        cfg = load_config(path)
        cfg.model_config()  # model overrides are checked against ModelConfig's fields
    msg = str(e.value)
    assert "c.toml" in msg
    for w in words:
        assert w in msg


def test_dict_round_trip_and_lr_schedule():
    cfg = load_config(CONFIGS / "kitti.toml")
    again = TrainConfig.from_dict(cfg.to_dict())
    assert again == cfg
    s = StageConfig(name="x", lr_schedule=((0, 1e-4), (40, 5e-5), (80, 1e-5)))
    assert [s.lr_at_epoch(e) for e in (0, 39, 40, 79, 80, 200)] == [1e-4, 1e-4, 5e-5, 5e-5, 1e-5, 1e-5]


def test_stage_amp_overrides_the_config():
    """The demo trains stage 1 with amp = auto (bf16 where native) and the frozen stages in fp32."""
    cfg = load_config(CONFIGS / "demo.toml")
    assert cfg.amp == "auto"
    assert [s.amp_mode(cfg.amp) for s in cfg.stages] == ["auto", "fp32", "fp32"]
    d = cfg.to_dict()
    assert [s["amp"] for s in d["stages"]] == [None, "fp32", "fp32"]
    d["stages"][0]["amp"] = "yes"
    with pytest.raises(ConfigError, match="amp"):
        TrainConfig.from_dict(d).validate()


def test_legacy_amp_bf16_key_maps_to_amp():
    """Configs and checkpoints written before ``amp`` keep loading, with the same meaning."""
    d = load_config(CONFIGS / "demo.toml").to_dict()
    d.pop("amp")
    d["amp_bf16"] = True
    d["stages"][1].pop("amp")
    d["stages"][1]["amp_bf16"] = False
    cfg = TrainConfig.from_dict(d)
    assert cfg.amp == "bf16" and cfg.stages[1].amp == "fp32"
    d["amp"] = "fp32"
    with pytest.raises(ConfigError, match="not both"):
        TrainConfig.from_dict(d)


@pytest.mark.parametrize("flags, expected", [({"avx512f", "avx512bw"}, False), ({"avx512f", "avx512_bf16"}, True),
                                             ({"amx_bf16", "amx_tile"}, True), (set(), False)])
def test_auto_amp_is_bf16_only_where_the_cpu_has_it(monkeypatch, flags, expected):
    from dbvio_runtime import cpu
    from dbvio_train.train.config import resolve_amp

    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))
    assert resolve_amp("auto", "cpu") is expected
    assert resolve_amp("bf16", "cpu") is True and resolve_amp("fp32", "cpu") is False
    with pytest.raises(ConfigError):
        resolve_amp("fp16", "cpu")


def test_config_paths_resolve_relative_to_the_config_file(tmp_path, monkeypatch):
    from dbvio_train.train.config import load_config

    exp = tmp_path / "exp"
    exp.mkdir()
    (exp / "kitti.toml").write_text('[data]\nkind = "kitti"\nroot = "data/kitti"\nraw_root = "../raw"\n'
                                    'cache_dir = "/abs/cache"\ntrain_sequences = ["00"]\n'
                                    'kitti_clock_offset_s = 0.25\n[[stages]]\nname = "a"\n')
    monkeypatch.chdir(tmp_path)  # launched from elsewhere: the same data
    cfg = load_config("exp/kitti.toml")
    assert cfg.data.root == str((exp / "data" / "kitti").resolve())
    assert cfg.data.raw_root == str((exp / "../raw").resolve())
    assert cfg.data.cache_dir == "/abs/cache" and cfg.data.kitti_clock_offset_s == 0.25


def test_precision_on_cuda_is_bf16_where_supported_else_fp16(monkeypatch):
    import torch

    from dbvio_train.train.config import resolve_precision

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision("auto", "cuda") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", "cuda") == "fp16" and resolve_precision("fp16", "cuda") == "fp16"
    assert resolve_precision("fp32", "cuda") == "fp32"
    with pytest.raises(ConfigError, match="needs CUDA"):
        resolve_precision("fp16", "cpu")


def test_stage_age_init_is_checked_against_its_choices_and_the_model():
    d = load_config(CONFIGS / "demo.toml").to_dict()
    d["stages"][1]["age_init"] = "from_raw"
    d["model"]["use_age"] = True
    assert TrainConfig.from_dict(d).stages[1].age_init == "from_raw"
    d["stages"][1]["age_init"] = "copy"
    with pytest.raises(ConfigError, match="age_init"):
        TrainConfig.from_dict(d).validate()
    d["stages"][1]["age_init"] = "from_raw"
    d["model"]["use_age"] = False
    with pytest.raises(ConfigError, match="needs a model with AGE"):
        TrainConfig.from_dict(d).validate()


def test_the_per_frame_exposure_augmentation_reaches_the_training_windows(tmp_path):
    """``[data] augment_frame_gain``: each frame's extra gain in the training windows (default: the 0.03 of before)."""
    from dbvio_train.data.synthetic import make_sequence
    from dbvio_train.train.loop import _build_dataset

    seq = make_sequence("car", seconds=1.0, height=32, width=64, seed=3)
    for extra, want in (("", 0.03), ("augment_frame_gain = 0.15\n", 0.15)):
        text = BASE.replace('kind = "synthetic"', 'kind = "synthetic"\naugment = true\n' + extra)
        cfg = load_config(_write(tmp_path, text))
        ds = _build_dataset(cfg, cfg.model_config(), [seq])
        assert ds.augmentation.per_frame_gain == want
        assert ds.augmentation.sensor_noise == 0.0  # clean frames unless asked
    noisy = load_config(_write(tmp_path, BASE.replace('kind = "synthetic"',
                                                      'kind = "synthetic"\naugment = true\naugment_sensor_noise = 0.5\n')))
    assert _build_dataset(noisy, noisy.model_config(), [seq]).augmentation.sensor_noise == 0.5
    off = load_config(_write(tmp_path, BASE))
    assert _build_dataset(off, off.model_config(), [seq]).augmentation is None
