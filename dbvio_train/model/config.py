"""``ModelConfig``: every size and ablation switch of the network, JSON-safe.

The manifest and the checkpoints store ``to_dict()``; ``from_dict`` rebuilds the exact
network.  ``paper()`` follows the paper and its VS-VIO / SS-VIO baselines (256x512 input,
FlowNetS channels, visual 512, inertial 256, 2-layer LSTM of 1024); ``small()`` is a CPU
config that trains in minutes on two cores (tests, demo).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

from dbvio_runtime.errors import InputError
from dbvio_runtime.preprocess import DepthNormalisation


#: how a branch joins the visual and inertial features (``ModelConfig.fusion``)
FUSIONS = ("cmf", "concat")
#: the frame of the AGE attitude the AGE encoder reads (``ModelConfig.age_frame``)
AGE_FRAMES = ("carried", "window")
#: what turns the encoder map(s) into f_v (``ModelConfig.visual_head``)
VISUAL_HEADS = ("fused", "linear")


@dataclass(frozen=True)
class ModelConfig:
    """Network hyper-parameters; the defaults are :meth:`small` without its uncertainty heads.

    Attributes:
        height, width: network input size in pixels (frames are resized to it).
        width_mult: encoder channel multiplier (1.0 = FlowNetS / paper channels).
        use_db: dual-branch decoder (False = the single-LSTM "w/o DB" ablation).
        use_dgf: depth-guided fusion (False = RGB encoder alone).
        use_age: attitude-guided encoding (False = the rotation branch gets the raw IMU feature).
        age_rotation_prior: with AGE, the rotation output is the AGE relative rotation of the
            window (``dbvio_runtime.imu.age_relative_rotation``) plus the branch's regressed
            correction -- dbvio's addition to the paper (its AGE only feeds the encoder), which
            spares the network learning gyro integration to 1e-4 rad; ``paper()`` turns it off.
        imu_samples: IMU samples per frame pair, k + 1 (11 on KITTI).
        visual_dim, imu_dim: sizes of f_v and f_i / f~_i.
        cmf_dim, cmf_heads: token width and attention heads of the cross-modal fusion.
        hidden_size, lstm_layers: each branch's LSTM.
        dropout: dropout probability (active in training mode only).
        depth_min_m, depth_max_m: the depth normalisation of the DGF input, ``d_min / clip(d, d_min,
            d_max)`` (:class:`dbvio_runtime.preprocess.DepthNormalisation`): the model's own setting,
            used by its training windows, its evaluation and its export (the manifest records it).
        rotation_prior_without_age: apply ``age_rotation_prior`` in a model without the AGE encoder
            too (the attitude is integrated from the gyro either way; only the encoder is missing):
            the study's ``none_prior`` row, which separates the prior's effect from AGE's and DB's.
            Off by default, so ``use_age=False`` alone keeps meaning "no prior".
        fusion: how each branch joins f_v and the inertial feature: ``"cmf"`` (the cross-modal
            fusion, :mod:`.cmf`) or ``"concat"`` (plain concatenation, VS-VIO's ``fuse_method='cat'``).
        visual_head: ``"fused"`` (the VFM's 1x1 + 3x3 convolutions, then flatten + linear) or
            ``"linear"`` (flatten + linear on the encoder map alone, VS-VIO's ``visual_head``; no DGF).
        age_frame: the frame of the AGE attitude ``phi`` the AGE encoder reads: ``"carried"`` (the
            attitude carried along the sequence from ``R_0`` = the start's gravity-aligned attitude,
            as the runtime integrates it) or ``"window"`` (each window's attitude relative to its
            first sample, ``log(exp(phi_0)^T exp(phi_k))``: the paper's ``R_0`` read as the window's
            start).  ``"window"`` is a study diagnostic (row ``full_window_age``): the encoder then
            never sees the absolute heading; the runtime integrates the carried one, so the export
            refuses it.
        predict_uncertainty: each branch head also predicts a per-step diagonal log-variance of
            its outputs (``Branch.logvar_head``), trained by the Gaussian NLL beside the paper's
            loss (:func:`dbvio_train.losses.gaussian_nll`) -- dbvio's addition for downstream
            estimators that need a covariance with every pose.  The variance head reads a
            detached copy of the LSTM output, so the pose path trains exactly as without it.
            Off by default and in ``paper()`` (the paper's network), on in ``small()``.
        rgb_frame_norm: the RGB encoder standardises each frame of its pair (zero mean, a fixed
            spread, over the frame's pixels and channels) before its first convolution, inside the
            graph: an exposure change between the two frames -- an affine change of the input --
            cannot read as motion.  dbvio's addition, off by default and in ``paper()``; the
            runtime is unchanged (the exported graph carries it).
        rgb_gain_match: the RGB encoder scales the two frames of its pair to the pair's
            geometric-mean intensity before its first convolution, inside the graph
            (:func:`~dbvio_train.model.encoders.match_pair_gain`): an exposure change between
            the frames -- a common factor on a frame's display values -- cannot read as motion,
            and unlike ``rgb_frame_norm`` nothing is divided by a frame's contrast.  dbvio's
            addition, off by default and in ``paper()``; exclusive with ``rgb_frame_norm``.
    """

    height: int = 64
    width: int = 128
    width_mult: float = 0.25
    use_db: bool = True
    use_dgf: bool = True
    use_age: bool = True
    age_rotation_prior: bool = True
    imu_samples: int = 11
    visual_dim: int = 128
    imu_dim: int = 64
    cmf_dim: int = 32
    cmf_heads: int = 4
    hidden_size: int = 128
    lstm_layers: int = 2
    dropout: float = 0.2
    depth_min_m: float = 0.5
    depth_max_m: float = 100.0
    predict_uncertainty: bool = False
    rotation_prior_without_age: bool = False
    fusion: str = "cmf"
    visual_head: str = "fused"
    age_frame: str = "carried"
    rgb_frame_norm: bool = False
    rgb_gain_match: bool = False

    def __post_init__(self) -> None:
        for name in ("height", "width", "imu_samples", "visual_dim", "imu_dim", "cmf_dim", "cmf_heads",
                     "hidden_size", "lstm_layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"ModelConfig.{name} must be a positive int, got {v!r}")
        for name in ("use_db", "use_dgf", "use_age", "age_rotation_prior", "predict_uncertainty",
                     "rotation_prior_without_age", "rgb_frame_norm", "rgb_gain_match"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"ModelConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if self.rgb_frame_norm and self.rgb_gain_match:
            raise InputError("ModelConfig: rgb_frame_norm and rgb_gain_match are alternatives; set at most one")
        if self.fusion not in FUSIONS:
            raise InputError(f"ModelConfig.fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.age_frame not in AGE_FRAMES:
            raise InputError(f"ModelConfig.age_frame must be one of {AGE_FRAMES}, got {self.age_frame!r}")
        if self.visual_head not in VISUAL_HEADS:
            raise InputError(f"ModelConfig.visual_head must be one of {VISUAL_HEADS}, got {self.visual_head!r}")
        if self.visual_head == "linear" and self.use_dgf:
            raise InputError("ModelConfig.visual_head='linear' has no fusion convolutions: it needs use_dgf=False")
        if self.height < 8 or self.width < 8:
            raise InputError(f"ModelConfig input size must be >= 8x8, got {self.height}x{self.width}")
        if self.imu_samples < 2:
            raise InputError(f"ModelConfig.imu_samples (k + 1) must be >= 2, got {self.imu_samples}")
        if not (isinstance(self.width_mult, (int, float)) and 0.0 < float(self.width_mult) <= 4.0):
            raise InputError(f"ModelConfig.width_mult must be in (0, 4], got {self.width_mult!r}")
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= float(self.dropout) < 1.0):
            raise InputError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout!r}")
        for name in ("visual_dim", "imu_dim"):
            if getattr(self, name) % self.cmf_dim:
                raise InputError(
                    f"ModelConfig.{name}={getattr(self, name)} must be a multiple of cmf_dim={self.cmf_dim} "
                    "(the cross-modal fusion splits features into cmf_dim-wide tokens)"
                )
        if self.cmf_dim % self.cmf_heads:
            raise InputError(f"ModelConfig.cmf_dim={self.cmf_dim} must be a multiple of cmf_heads={self.cmf_heads}")
        self.depth_normalisation  # noqa: B018 -- validates depth_min_m < depth_max_m

    @property
    def rotation_prior(self) -> bool:
        """Whether the rotation output corrects the AGE relative rotation (``age_rotation_prior``, gated)."""
        return self.age_rotation_prior and (self.use_age or self.rotation_prior_without_age)

    @property
    def needs_phi(self) -> bool:
        """Whether a step needs the AGE attitude ``phi``: for the AGE encoder or for the rotation prior."""
        return self.use_age or self.rotation_prior

    @property
    def depth_normalisation(self) -> DepthNormalisation:
        """The model's depth normalisation (the one definition shared with the runtime)."""
        return DepthNormalisation(float(self.depth_min_m), float(self.depth_max_m))

    @classmethod
    def paper(cls) -> "ModelConfig":
        """The paper's network: 256x512, FlowNetS channels, visual 512, IMU 256, LSTM 2 x 1024."""
        return cls(height=256, width=512, width_mult=1.0, visual_dim=512, imu_dim=256, cmf_dim=64,
                   cmf_heads=4, hidden_size=1024, lstm_layers=2, dropout=0.2, age_rotation_prior=False)

    @classmethod
    def vsvio(cls, base: "ModelConfig | None" = None) -> "ModelConfig":
        """The VS-VIO peer (Yang et al., ECCV 2022, ``fuse_method='cat'``) at ``base``'s sizes (default
        :meth:`small`): FlowNetS encoder + linear visual head, 1-D conv IMU encoder, concatenation, one
        LSTM and its pose head -- this network with DB, DGF, AGE, CMF and the VFM convolutions off, and
        without dbvio's in-graph photometric normalisation (``rgb_frame_norm``, ``rgb_gain_match``): the
        peer as published.  ``paper()`` sizes give VS-VIO's published ones (visual 512, IMU 256, LSTM 2 x 1024)."""
        base = cls.small() if base is None else base
        return base.replace(use_db=False, use_dgf=False, use_age=False, age_rotation_prior=False,
                            rotation_prior_without_age=False, fusion="concat", visual_head="linear",
                            predict_uncertainty=False, rgb_frame_norm=False, rgb_gain_match=False)

    @classmethod
    def small(cls) -> "ModelConfig":
        """CPU config (64x128, quarter channels, hidden 128, uncertainty heads): trains in minutes on 2 cores."""
        return cls(predict_uncertainty=True)

    @property
    def num_imu_samples(self) -> int:
        """Alias of ``imu_samples`` (k + 1)."""
        return self.imu_samples

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (ints, floats, bools) of every field."""
        d = asdict(self)
        d["width_mult"] = float(d["width_mult"])
        d["dropout"] = float(d["dropout"])
        d["depth_min_m"], d["depth_max_m"] = float(d["depth_min_m"]), float(d["depth_max_m"])
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error, missing keys take the defaults."""
        if not isinstance(d, Mapping):
            raise InputError(f"ModelConfig.from_dict expects a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"ModelConfig.from_dict: unknown keys {unknown}; known: {sorted(known)}")
        return cls(**dict(d))

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with some fields changed (validated again)."""
        return type(self).from_dict({**self.to_dict(), **changes})
