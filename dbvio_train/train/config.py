"""Training configuration: TOML file -> frozen dataclasses, validated up front.

Why dataclasses and not a dict: a typo in a config key (``lerning_rate``) must fail at load
time with the file and key named, not silently train with a default for a day.  The model
section is kept as a preset name plus overrides and turned into ``ModelConfig`` lazily
(:meth:`TrainConfig.model_config`), so this module imports without torch.

Units: learning rates per optimizer step, epochs as full passes over the training windows,
``lr_schedule`` milestones in epochs of the stage.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dbvio_train.errors import ConfigError

DATASET_KINDS = ("synthetic", "kitti", "euroc")
DECODERS = ("single", "dual")
MODEL_PRESETS = ("paper", "small")
DEVICES = ("cpu", "cuda")
#: mixed precision: ``auto`` = bf16 autocast only where the device computes bf16 natively
#: (CPU: ``amx_bf16``/``avx512_bf16``; CUDA: ``torch.cuda.is_bf16_supported()``), else fp32
AMP_MODES = ("auto", "bf16", "fp16", "fp32")
AGE_INITS = ("keep", "from_raw")
#: validation metrics the best checkpoint can be kept by (lower is better)
BEST_METRICS = ("t_rel", "r_rel", "ate")


@dataclass(frozen=True)
class DataConfig:
    """Where windows come from.  ``root`` is the dataset root (KITTI odometry root or the folder
    holding the EuRoC sequence folders); synthetic data is generated from the ``synthetic_*`` fields."""

    kind: str = "synthetic"
    root: str | None = None  # relative paths are relative to the config file (load_config)
    raw_root: str | None = None  # KITTI raw drives (OXTS IMU); None = the loader's default
    train_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    #: held-out sequences validated during training (default: test_sequences; see TrainConfig.val_every_epochs)
    val_sequences: tuple[str, ...] | None = None
    stride: int = 1
    augment: bool = False
    #: with ``augment``: each frame's extra exposure gain is drawn from ``1 +- augment_frame_gain`` (on top
    #: of the window's gain), the frame-to-frame auto-exposure change a pair can show
    #: (``data.windows.Augmentation.per_frame_gain``)
    augment_frame_gain: float = 0.03
    #: with ``augment``: the fraction of windows that get shot and read noise of a sensor drawn from the
    #: training imaging family (``data.windows.Augmentation.sensor_noise``); 0 = clean frames, as rendered
    augment_sensor_noise: float = 0.0
    #: KITTI camera-IMU tie when <drive>_sync/image_02/timestamps.txt is absent: raw time of the first
    #: odometry frame minus the drive's first OXTS stamp (s).  Never guessed (dbvio_runtime.kitti_reader)
    kitti_clock_offset_s: float | None = None
    #: EuRoC: remap the distorted cam0 into a pinhole virtual camera (the runtime's CameraRemap)
    undistort: bool = True
    #: frame cache folder (decoded, resized uint8 frames / float16 depth, memory-mapped; shared by every
    #: rank, resume and evaluation); None = no cache (frames decoded into RAM per process)
    cache_dir: str | None = None
    # synthetic generation (kind = "synthetic"); sequence names are "<preset>_<seed>"
    synthetic_preset: str = "car"
    synthetic_seconds: float = 10.0
    synthetic_height: int = 64
    synthetic_width: int = 128
    synthetic_num_train: int = 2
    synthetic_num_test: int = 1
    synthetic_seed: int = 0

    def validate(self, where: str) -> None:
        _choice(self.kind, DATASET_KINDS, f"{where}.kind")
        if self.kind != "synthetic" and self.root is None:
            raise ConfigError(f"{where}.root is required for dataset kind {self.kind!r}")
        if self.kind != "synthetic" and not self.train_sequences:
            raise ConfigError(f"{where}.train_sequences is empty")
        _positive(self.stride, f"{where}.stride")
        if not (0.0 <= float(self.augment_frame_gain) < 1.0):
            raise ConfigError(f"{where}.augment_frame_gain must be in [0, 1), got {self.augment_frame_gain!r}")
        if not (0.0 <= float(self.augment_sensor_noise) <= 1.0):
            raise ConfigError(f"{where}.augment_sensor_noise must be a fraction in [0, 1], "
                              f"got {self.augment_sensor_noise!r}")
        _positive(self.synthetic_seconds, f"{where}.synthetic_seconds")
        _positive(self.synthetic_height, f"{where}.synthetic_height")
        _positive(self.synthetic_width, f"{where}.synthetic_width")
        _positive(self.synthetic_num_train, f"{where}.synthetic_num_train")
        if self.synthetic_num_test < 0:
            raise ConfigError(f"{where}.synthetic_num_test must be >= 0")


@dataclass(frozen=True)
class StageConfig:
    """One stage of the paper's staged schedule.

    ``train`` names what is optimised: ``"frontend"`` (``model.frontend_parameters()``),
    ``"decoder"`` (``model.decoder_parameters(decoder)``), ``"all"``, or a top-level submodule
    attribute of the model (e.g. ``"inertial_age"``).  Empty = everything the stage's decoder
    uses, minus the front-end when ``freeze_frontend``.  Frozen modules also run in eval mode
    (batch-norm statistics and dropout frozen).  ``use_age = false`` feeds zeros for the AGE
    attitude input (the EuRoC stage that trains the dual decoder before AGE is switched on).
    ``lr_schedule`` = ``[[epoch, lr], ...]`` piecewise constant (first entry at epoch 0).
    """

    name: str
    decoder: str = "single"
    freeze_frontend: bool = False
    train: tuple[str, ...] = ()
    use_age: bool = True
    epochs: int = 1
    steps_per_epoch: int | None = None  # None = one full pass over the training windows
    lr_schedule: tuple[tuple[int, float], ...] = ((0, 1e-4),)
    weight_decay: float = 5e-6
    betas: tuple[float, float] = (0.9, 0.999)
    alpha: float = 100.0
    lambda1: float = 0.0
    lambda2: float = 0.0
    #: mixed precision of this stage (one of :data:`AMP_MODES`; None: the config's ``amp``).  bf16
    #: pays where the backward runs through the encoders; a frozen-front-end stage can be faster in fp32
    amp: str | None = None
    #: the AGE encoder at the start of this stage (one of :data:`AGE_INITS`): ``"keep"`` as it is (fresh
    #: from the model's initialisation if no earlier stage trained it), ``"from_raw"`` a copy of the raw
    #: inertial encoder with the attitude inputs at zero weight (:meth:`DBVIO.init_age_from_raw`), so an
    #: AGE stage on a trained front-end starts where the no-AGE model is; applied once, when the stage
    #: starts (never on a resume inside it)
    age_init: str = "keep"

    def validate(self, where: str) -> None:
        _choice(self.age_init, AGE_INITS, f"{where}.age_init")
        if self.amp is not None:
            _choice(self.amp, AMP_MODES, f"{where}.amp")
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"{where}.name must be a non-empty identifier, got {self.name!r}")
        _choice(self.decoder, DECODERS, f"{where}.decoder")
        _positive(self.epochs, f"{where}.epochs")
        if self.steps_per_epoch is not None:
            _positive(self.steps_per_epoch, f"{where}.steps_per_epoch")
        if not self.lr_schedule or self.lr_schedule[0][0] != 0:
            raise ConfigError(f"{where}.lr_schedule must start with [0, lr], got {self.lr_schedule!r}")
        epochs = [e for e, _ in self.lr_schedule]
        if epochs != sorted(set(epochs)):
            raise ConfigError(f"{where}.lr_schedule epochs must be strictly increasing, got {epochs}")
        for _, lr in self.lr_schedule:
            _positive(lr, f"{where}.lr_schedule lr")
        if self.weight_decay < 0:
            raise ConfigError(f"{where}.weight_decay must be >= 0")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"{where}.betas must lie in [0, 1), got {self.betas}")
        for k in ("alpha", "lambda1", "lambda2"):
            if getattr(self, k) < 0:
                raise ConfigError(f"{where}.{k} must be >= 0")

    def amp_mode(self, default: str) -> str:
        """This stage's mixed-precision mode (its own, else the config's ``default``)."""
        return default if self.amp is None else self.amp

    def lr_at_epoch(self, epoch: int) -> float:
        """Piecewise-constant learning rate of the stage at ``epoch`` (0-based)."""
        lr = self.lr_schedule[0][1]
        for start, value in self.lr_schedule:
            if epoch >= start:
                lr = value
        return lr


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; ``model`` = ``{"preset": "paper"|"small", **ModelConfig overrides}``."""

    data: DataConfig = field(default_factory=DataConfig)
    model: Mapping[str, Any] = field(default_factory=lambda: {"preset": "small"})
    stages: tuple[StageConfig, ...] = (StageConfig(name="frontend"),)
    batch_size: int = 16
    seq_len: int = 11  # frames per training window (seq_len - 1 relative poses)
    grad_clip_norm: float = 5.0  # 0 = off
    seed: int = 0
    amp: str = "auto"  # bf16 autocast of the forward pass (see AMP_MODES); the loss stays fp32
    device: str = "cpu"  # "cpu" | "cuda" (under torchrun: cuda:LOCAL_RANK, nccl)
    num_workers: int = 0
    checkpoint_every_steps: int = 0  # 0 = at the end of every epoch only
    log_every_steps: int = 1
    #: optional FlowNetS(-BN) checkpoint file (the public flownets_bn layout: {"state_dict": {conv1.0.weight,
    #: ...}}) whose convolutions initialise the RGB encoder and, first layer frame-averaged, the depth encoder
    #: of a fresh run (dbvio_train.model.load_flownet_state_dict), as VS-VIO and the paper's lineage do;
    #: relative to the config file.  None = random initialisation
    flownet_init: str | None = None
    #: optional checkpoint whose trained front-end (DBVIO.frontend_modules) initialises a fresh run
    #: (dbvio_train.train.checkpoint.load_frontend): the paper's later stages on a frozen stage-1
    #: front-end, shared by models that differ only in the decoder (dbvio-study); relative to the
    #: config file.  None = the front-end starts as flownet_init / random
    init_frontend: str | None = None
    #: validate on data.val_sequences (default: the test sequences) every N epochs of every stage (0 = off)
    val_every_epochs: int = 0
    #: the rule that keeps checkpoints/best.pt: the lowest value of this validation metric, averaged over
    #: the validation sequences ("t_rel" = KITTI t_rel %, "r_rel" = deg/100 m, "ate" = ATE RMSE m);
    #: ties keep the earlier checkpoint
    best_metric: str = "t_rel"

    def validate(self, where: str = "config") -> None:
        self.data.validate(f"{where}.data")
        preset = self.model.get("preset", "small")
        _choice(preset, MODEL_PRESETS, f"{where}.model.preset")
        mcfg = self.model_config(where)  # unknown model keys / bad values fail at load time too
        if not self.stages:
            raise ConfigError(f"{where}.stages is empty")
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ConfigError(f"{where}.stages: duplicate stage names {names}")
        for i, s in enumerate(self.stages):
            s.validate(f"{where}.stages[{i}]")
            if s.age_init == "from_raw" and not mcfg.use_age:
                raise ConfigError(f"{where}.stages[{i}].age_init = 'from_raw' needs a model with AGE "
                                  "(model.use_age = true)")
        _choice(self.device, DEVICES, f"{where}.device")
        _choice(self.amp, AMP_MODES, f"{where}.amp")
        _positive(self.batch_size, f"{where}.batch_size")
        if self.seq_len < 2:
            raise ConfigError(f"{where}.seq_len must be >= 2 (frames per window), got {self.seq_len}")
        if self.grad_clip_norm < 0:
            raise ConfigError(f"{where}.grad_clip_norm must be >= 0")
        if self.num_workers < 0 or self.checkpoint_every_steps < 0:
            raise ConfigError(f"{where}.num_workers / checkpoint_every_steps must be >= 0")
        _positive(self.log_every_steps, f"{where}.log_every_steps")
        if self.val_every_epochs < 0:
            raise ConfigError(f"{where}.val_every_epochs must be >= 0")
        _choice(self.best_metric, BEST_METRICS, f"{where}.best_metric")

    def model_config(self, where: str = "config"):
        """Build the ``ModelConfig``: the preset, then the overrides (unknown fields / bad values -> ConfigError)."""
        from dbvio_runtime.errors import InputError
        from dbvio_train.model import ModelConfig

        overrides = {k: v for k, v in self.model.items() if k != "preset"}
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"{where}.model: unknown key(s) {unknown}; known: {sorted(known)}")
        base = getattr(ModelConfig, self.model.get("preset", "small"))()
        try:
            return ModelConfig.from_dict({**base.to_dict(), **overrides})
        except InputError as e:
            raise ConfigError(f"{where}.model: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of builtins (lists, not tuples) for checkpoints and TOML-like round trips."""
        return _to_builtin(dataclasses.asdict(self) | {"model": dict(self.model)})

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], where: str = "config") -> "TrainConfig":
        raw = _legacy_amp(raw, where)
        data = _build(DataConfig, raw.pop("data", {}), f"{where}.data")
        model = raw.pop("model", {"preset": "small"})
        if not isinstance(model, Mapping):
            raise ConfigError(f"{where}.model must be a table")
        stages_raw = raw.pop("stages", None)
        if not isinstance(stages_raw, list) or not stages_raw:
            raise ConfigError(f"{where}: at least one [[stages]] table is required")
        stages = tuple(_build(StageConfig, _legacy_amp(s, f"{where}.stages[{i}]"), f"{where}.stages[{i}]")
                       for i, s in enumerate(stages_raw))
        cfg = _build(cls, raw, where, data=data, model=dict(model), stages=stages)
        cfg.validate(where)
        return cfg


def load_config(path: str | Path) -> TrainConfig:
    """Read a TOML training config; every error names the file."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError("config file not found", path) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"invalid TOML: {e}", path) from None
    try:
        cfg = TrainConfig.from_dict(raw, where=path.name)
    except ConfigError as e:
        if e.path is None:
            raise ConfigError(str(e), path) from None
        raise
    return resolve_paths(cfg, path.parent)


def resolve_paths(cfg: TrainConfig, base: str | Path) -> TrainConfig:
    """Relative data paths (root, raw_root, cache_dir) made absolute against ``base``, the config's folder.

    Why: ``dbvio-train --config /srv/exp/kitti.toml`` launched from another folder (a job scheduler,
    torchrun) must read the same data; the checkpoint then records absolute paths for dbvio-eval.
    """
    base = Path(base).resolve()
    fix = {k: str((base / v).resolve()) for k in ("root", "raw_root", "cache_dir")
           if isinstance(v := getattr(cfg.data, k), str) and not Path(v).expanduser().is_absolute()}
    fix.update({k: str(Path(v).expanduser()) for k in ("root", "raw_root", "cache_dir")
                if isinstance(v := getattr(cfg.data, k), str) and v.startswith("~")})
    if fix:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **fix))
    for key in ("flownet_init", "init_frontend"):
        f = getattr(cfg, key)
        if isinstance(f, str) and not Path(f).expanduser().is_absolute():
            cfg = dataclasses.replace(cfg, **{key: str((base / f).resolve())})
    return cfg


def resolve_precision(mode: str, device_type: str) -> str:
    """The autocast precision ``mode`` means on this machine's ``device_type`` ("cpu" | "cuda"):
    ``"bf16"``, ``"fp16"`` (CUDA only, with a ``GradScaler``) or ``"fp32"``.

    ``auto`` asks the hardware.  CPU: emulated bf16 on a CPU without it was found to train slower
    than fp32 (on an AVX-512 CPU without ``avx512_bf16``; ``benchmarks/train_speed.py`` measures
    both side by side), so it is bf16 only where native, else
    fp32.  CUDA: bf16 where the GPU computes it (``torch.cuda.is_bf16_supported()``: Ampere and
    later), else fp16 with loss scaling (its 5-bit exponent underflows small gradients otherwise).
    """
    _choice(mode, AMP_MODES, "amp")
    if mode == "fp16" and device_type != "cuda":
        raise ConfigError("amp = 'fp16' needs CUDA (CPU autocast is bf16 or nothing)")
    if mode != "auto":
        return mode
    if device_type == "cuda":
        import torch

        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    from dbvio_runtime.cpu import has_native_bf16

    return "bf16" if has_native_bf16() else "fp32"


def resolve_amp(mode: str, device_type: str) -> bool:
    """Whether ``mode`` means bf16 autocast on ``device_type`` (:func:`resolve_precision` == "bf16")."""
    return resolve_precision(mode, device_type) == "bf16"


# --- helpers -------------------------------------------------------------------------------


def _legacy_amp(raw: Any, where: str) -> Any:
    """Configs (and checkpoints) written before ``amp`` said ``amp_bf16 = true|false``: map it."""
    if not isinstance(raw, Mapping) or "amp_bf16" not in raw:
        return dict(raw) if isinstance(raw, Mapping) else raw
    raw = dict(raw)
    old = raw.pop("amp_bf16")
    if "amp" in raw:
        raise ConfigError(f"{where}: give amp or the older amp_bf16, not both")
    if old is not None:
        if not isinstance(old, bool):
            raise ConfigError(f"{where}.amp_bf16 must be true, false or absent, got {old!r}")
        raw["amp"] = "bf16" if old else "fp32"
    return raw


def _build(cls, raw: Any, where: str, **given: Any):
    """Instantiate dataclass ``cls`` from a TOML table, refusing unknown keys, coercing lists to tuples."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where} must be a table, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        kwargs[name] = _tuplify(value) if isinstance(value, list) else value
    kwargs.update(given)
    try:
        return cls(**kwargs)
    except TypeError as e:  # a required field missing
        raise ConfigError(f"{where}: {e}") from None


def _tuplify(v: Any) -> Any:
    return tuple(_tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


def _to_builtin(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _to_builtin(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_to_builtin(x) for x in v]
    return v


def _choice(value: Any, options: tuple[str, ...], where: str) -> None:
    if value not in options:
        raise ConfigError(f"{where} must be one of {list(options)}, got {value!r}")


def _positive(value: Any, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
        raise ConfigError(f"{where} must be a positive number, got {value!r}")
