"""``DBVIO``: the assembled network of the paper, stepwise by construction.

One step (frame pair t -> t+1, paper Fig. 1)::

    rgb pair (B,6,H,W)  -> rgb_encoder   -> F_rgb --+
    depth pair (B,2,H,W)-> depth_encoder -> F_d ----+-> visual_fusion -> f_v
    imu (B,k+1,6)               -> inertial_raw -> f~_i
    [imu, phi] (B,k+1,9)        -> inertial_age -> f_i        (raw f~_i if not use_age)
    dual:   branch_rot(f_v, f_i, h_r, c_r[, prior]) -> rotvec;  branch_trans(f_v, f~_i, h_t, c_t) -> trans
    single: branch_single(f_v, f_i, h, c) -> [rotvec, trans]

With ``cfg.rotation_prior`` (``age_rotation_prior`` with AGE, or with
``rotation_prior_without_age``) the rotation branch outputs a correction to
``prior = log(exp(phi_0)^T exp(phi_k))``, the window's relative rotation integrated by AGE.

``forward`` over a window is literally the Python loop of :meth:`DBVIO.step` carrying the
state, so the per-step ONNX graphs reproduce training exactly.  Output poses are
``[rotvec (rad), trans (m)]`` of frame t+1 in camera frame t (``delta_t = inv(T_t) T_{t+1}``).

Parameter groups (the paper's schedule): stage 1 trains :meth:`frontend_parameters` with
``decoder_parameters("single")``; stage 2 freezes the front-end (:meth:`freeze_frontend`)
and trains ``decoder_parameters("dual")``.  The front-end is the RGB/depth encoders, the
visual fusion and the raw inertial encoder; the AGE encoder belongs to the decoder groups,
because the paper trains "the dual-stream LSTM and the AGE module" after the front-end.

Which inertial feature the single branch takes (:attr:`DBVIO.single_inertial`): in a DB
model it is the stage-1 scaffold and takes the raw f~_i, so stage 1 trains the raw
encoder that stage 2 then freezes (AGE is trained only in stage 2, as in the paper); in a
"w/o DB" model (``use_db=False``) it is the final decoder and takes the AGE feature f_i
when ``use_age``; the raw encoder is then unused and left out of the parameter groups.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor, nn

from dbvio_runtime.errors import InputError, StateError

from ..geometry_torch import so3_exp, so3_log
from .config import ModelConfig
from .decoder import Branch
from .encoders import FlowNetEncoder
from .inertial import InertialEncoder
from .visual_fusion import VisualFusion

DECODERS = ("dual", "single")
State = tuple[Tensor, ...]


class DBVIO(nn.Module):
    """DB-VIO network for :class:`ModelConfig` ``cfg``; see the module docstring."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if not isinstance(cfg, ModelConfig):
            raise InputError(f"DBVIO expects a ModelConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        wm = cfg.width_mult
        self.rgb_encoder = FlowNetEncoder(6, wm, frame_norm=cfg.rgb_frame_norm, gain_match=cfg.rgb_gain_match)
        self.depth_encoder = FlowNetEncoder(2, wm) if cfg.use_dgf else None
        map_hw = FlowNetEncoder.output_hw(cfg.height, cfg.width)
        self.visual_fusion = VisualFusion(self.rgb_encoder.out_channels, map_hw, cfg.visual_dim, cfg.use_dgf, cfg.dropout,
                                          convs=cfg.visual_head == "fused")
        self.inertial_raw = InertialEncoder(6, cfg.imu_samples, cfg.imu_dim, wm, cfg.dropout)
        self.inertial_age = InertialEncoder(9, cfg.imu_samples, cfg.imu_dim, wm, cfg.dropout) if cfg.use_age else None

        def branch(out_dim: int, residual: bool = False) -> Branch:
            return Branch(out_dim, cfg.visual_dim, cfg.imu_dim, cfg.cmf_dim, cfg.cmf_heads, cfg.hidden_size,
                          cfg.lstm_layers, cfg.dropout, rotation_residual=residual,
                          uncertainty=cfg.predict_uncertainty, fusion=cfg.fusion)

        prior = cfg.rotation_prior
        self.branch_rot = branch(3, prior) if cfg.use_db else None
        self.branch_trans = branch(3) if cfg.use_db else None
        self.branch_single = branch(6, prior and not cfg.use_db)
        self._frontend_frozen = False

    # ------------------------------------------------------------------ helpers
    @property
    def default_decoder(self) -> str:
        return "dual" if self.cfg.use_db else "single"

    def _decoder(self, decoder: str | None) -> str:
        d = self.default_decoder if decoder is None else decoder
        if d not in DECODERS:
            raise InputError(f"decoder must be one of {DECODERS}, got {d!r}")
        if d == "dual" and not self.cfg.use_db:
            raise InputError("decoder 'dual' needs ModelConfig.use_db=True; this model has the single LSTM only")
        return d

    @property
    def single_inertial(self) -> str:
        """``"age"`` or ``"raw"``: the inertial feature of the single branch (module docstring)."""
        return "age" if (self.cfg.use_age and not self.cfg.use_db) else "raw"

    def rotation_prior(self, phi: Tensor | None) -> Tensor:
        """``phi (B,k+1,3) -> (B,3)``: the AGE relative rotation of the window (the rotation prior).

        The torch twin of :func:`dbvio_runtime.imu.age_relative_rotation` (tested against it).
        At least float32 and outside autocast: under bf16 autocast the matrix product would round the
        prior to 8 mantissa bits (~4e-3 relative, about the size of the correction the branch
        learns), which was found to raise the demo's stage-2 r_rel by an order of magnitude
        (``tests/test_model.py`` checks the prior stays float32 under bf16 autocast).
        """
        if phi is None:
            raise InputError("phi (AGE attitude, (B, k+1, 3)) is required for the AGE rotation prior")
        return self.window_attitude(phi[:, [0, -1]])[:, -1]

    @property
    def uses_raw_inertial(self) -> bool:
        """False only for use_db=False, use_age=True, where no branch consumes f~_i."""
        return self.cfg.use_db or not self.cfg.use_age

    def _ref(self) -> Tensor:
        return self.branch_single.head[-1].weight

    # ------------------------------------------------------------------ step pieces
    def encode_visual(self, rgb_pair: Tensor, depth_pair: Tensor | None = None) -> Tensor:
        """``rgb_pair (B,6,H,W)``, ``depth_pair (B,2,H,W)`` (needed if ``use_dgf``) -> ``f_v (B, visual_dim)``."""
        h, w = self.cfg.height, self.cfg.width
        if rgb_pair.ndim != 4 or tuple(rgb_pair.shape[1:]) != (6, h, w):
            raise InputError(f"rgb_pair: expected (B, 6, {h}, {w}), got {tuple(rgb_pair.shape)}")
        rgb_map = self.rgb_encoder(rgb_pair)
        if self.depth_encoder is None:
            return self.visual_fusion(rgb_map)
        if depth_pair is None:
            raise InputError("depth_pair is required: this model uses depth-guided fusion (use_dgf=True)")
        if depth_pair.ndim != 4 or tuple(depth_pair.shape[1:]) != (2, h, w) or depth_pair.shape[0] != rgb_pair.shape[0]:
            raise InputError(f"depth_pair: expected ({rgb_pair.shape[0]}, 2, {h}, {w}), got {tuple(depth_pair.shape)}")
        return self.visual_fusion(rgb_map, self.depth_encoder(depth_pair))

    def encode_inertial(self, imu: Tensor, phi: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``imu (B,k+1,6)`` [gyro rad/s, acc m/s^2], ``phi (B,k+1,3)`` rad -> ``(f_i_rot, f_i_trans)``.

        ``f_i_trans`` is the raw encoding f~_i; ``f_i_rot`` the AGE encoding f_i when
        ``use_age`` (then ``phi`` is required), else f~_i again.
        """
        f_raw = self.inertial_raw(imu)
        if self.inertial_age is None:
            return f_raw, f_raw
        return self.encode_age(imu, phi), f_raw

    def encode_age(self, imu: Tensor, phi: Tensor | None) -> Tensor:
        """AGE encoding f_i of ``[imu, phi]`` (B, k+1, 9); needs ``use_age``."""
        if self.inertial_age is None:
            raise InputError("encode_age: this model has no AGE encoder (use_age=False)")
        if phi is None:
            raise InputError("phi (AGE attitude, (B, k+1, 3)) is required: this model uses AGE (use_age=True)")
        if phi.shape[:-1] != imu.shape[:-1] or phi.shape[-1] != 3:
            raise InputError(f"phi: expected {tuple(imu.shape[:-1]) + (3,)}, got {tuple(phi.shape)}")
        if self.cfg.age_frame == "window":
            phi = self.window_attitude(phi)
        return self.inertial_age(torch.cat([imu, phi], -1))

    @staticmethod
    def window_attitude(phi: Tensor) -> Tensor:
        """``phi (B,k+1,3) -> (B,k+1,3)``: each sample's attitude in the window's first,
        ``log(exp(phi_0)^T exp(phi_k))`` (``ModelConfig.age_frame="window"``; its last sample is
        :meth:`rotation_prior`), at least float32 and outside autocast (see there)."""
        with torch.autocast(device_type=phi.device.type, enabled=False):
            p = phi if phi.dtype == torch.float64 else phi.float()
            R = so3_exp(p)
            return so3_log(R[:, :1].transpose(-1, -2) @ R)

    @torch.no_grad()
    def init_age_from_raw(self) -> None:
        """Start the AGE encoder as a copy of the raw inertial encoder, its attitude inputs at zero weight.

        Why: a frozen-front-end stage reuses the trained f~_i encoder, but a fresh AGE encoder starts
        from scratch there, so an AGE row is handicapped against a no-AGE row of the same steps.  After
        this call ``encode_age(imu, phi) == inertial_raw(imu)`` for every ``phi`` (function-preserving);
        the attitude columns of the first convolution still get gradients, so training can use them
        (``StageConfig.age_init = "from_raw"``).
        """
        if self.inertial_age is None:
            raise InputError("init_age_from_raw: this model has no AGE encoder (use_age=False)")
        raw, age = self.inertial_raw.state_dict(), self.inertial_age.state_dict()
        first = "conv.0.weight"  # (out, in_ch, kernel): the only tensor whose shape differs (6 vs 9 inputs)
        for key, value in raw.items():
            if key == first:
                age[key].zero_()
                age[key][:, : value.shape[1]].copy_(value)
            else:
                age[key].copy_(value)

    def initial_state(self, batch: int, decoder: str | None = None) -> State:
        """Zero state: ``(h_r, c_r, h_t, c_t)`` for "dual", ``(h, c)`` for "single", each (layers, B, hidden)."""
        d = self._decoder(decoder)
        ref = self._ref()
        shape = (self.cfg.lstm_layers, int(batch), self.cfg.hidden_size)
        n = 4 if d == "dual" else 2
        return tuple(torch.zeros(shape, dtype=ref.dtype, device=ref.device) for _ in range(n))

    def step(
        self,
        rgb_pair: Tensor,
        depth_pair: Tensor | None,
        imu: Tensor,
        phi: Tensor | None,
        state: State,
        decoder: str | None = None,
        return_logvar: bool = False,
    ) -> tuple[Tensor, ...]:
        """One frame pair -> ``(pose6 (B,6) [rotvec rad, trans m], new_state)``.

        ``return_logvar`` (needs ``cfg.predict_uncertainty``): ``(pose6, logvar6 (B,6), new_state)``,
        the predicted log-variances of the six outputs (rad^2, m^2), in the same order.
        """
        d = self._decoder(decoder)
        if return_logvar and not self.cfg.predict_uncertainty:
            raise InputError("return_logvar needs ModelConfig.predict_uncertainty=True")
        n = 4 if d == "dual" else 2
        if not isinstance(state, (tuple, list)) or len(state) != n:
            raise StateError(f"decoder {d!r} needs a state of {n} tensors, got {type(state).__name__} "
                             f"of length {len(state) if isinstance(state, (tuple, list)) else '?'}")
        f_v = self.encode_visual(rgb_pair, depth_pair)
        if d == "single":
            f_i = self.encode_age(imu, phi) if self.single_inertial == "age" else self.inertial_raw(imu)
            prior = self.rotation_prior(phi) if self.branch_single.rotation_residual else None
            pose, h, c, *lv = self.branch_single(f_v, f_i, *state, prior, return_logvar=return_logvar)
            return (pose, lv[0], (h, c)) if return_logvar else (pose, (h, c))
        f_i_rot, f_i_trans = self.encode_inertial(imu, phi)
        h_r, c_r, h_t, c_t = state
        prior = self.rotation_prior(phi) if self.branch_rot.rotation_residual else None
        rot, h_r, c_r, *lv_r = self.branch_rot(f_v, f_i_rot, h_r, c_r, prior, return_logvar=return_logvar)
        trans, h_t, c_t, *lv_t = self.branch_trans(f_v, f_i_trans, h_t, c_t, return_logvar=return_logvar)
        pose, new_state = torch.cat([rot, trans], -1), (h_r, c_r, h_t, c_t)
        return (pose, torch.cat(lv_r + lv_t, -1), new_state) if return_logvar else (pose, new_state)

    # ------------------------------------------------------------------ sequence
    def forward(
        self,
        rgb: Tensor,
        depth: Tensor | None,
        imu: Tensor,
        phi: Tensor | None,
        state: State | None = None,
        decoder: str | None = None,
        return_logvar: bool = False,
    ) -> tuple[Tensor, ...]:
        """Window forward: ``rgb (B,L,3,H,W)``, ``depth (B,L,1,H,W)``, ``imu (B,L-1,k+1,6)``,
        ``phi (B,L-1,k+1,3)`` -> ``(poses (B,L-1,6), state)``; the loop of :meth:`step`.
        ``return_logvar``: ``(poses, logvars (B,L-1,6), state)`` (see :meth:`step`)."""
        d = self._decoder(decoder)
        if rgb.ndim != 5 or rgb.shape[2] != 3 or rgb.shape[1] < 2:
            raise InputError(f"rgb: expected (B, L >= 2, 3, H, W), got {tuple(rgb.shape)}")
        b, seq = rgb.shape[0], rgb.shape[1]
        k1 = self.cfg.imu_samples
        if imu.ndim != 4 or tuple(imu.shape) != (b, seq - 1, k1, 6):
            raise InputError(f"imu: expected ({b}, {seq - 1}, {k1}, 6), got {tuple(imu.shape)}")
        if phi is not None and tuple(phi.shape) != (b, seq - 1, k1, 3):
            raise InputError(f"phi: expected ({b}, {seq - 1}, {k1}, 3), got {tuple(phi.shape)}")
        if self.cfg.use_dgf:
            if depth is None:
                raise InputError("depth is required: this model uses depth-guided fusion (use_dgf=True)")
            if depth.ndim != 5 or tuple(depth.shape[:3]) != (b, seq, 1) or depth.shape[3:] != rgb.shape[3:]:
                raise InputError(f"depth: expected ({b}, {seq}, 1, {rgb.shape[3]}, {rgb.shape[4]}), "
                                 f"got {tuple(depth.shape)}")
        if state is None:
            state = self.initial_state(b, d)
        poses, logvars = [], []
        for i in range(seq - 1):
            rgb_pair = torch.cat([rgb[:, i], rgb[:, i + 1]], 1)
            depth_pair = torch.cat([depth[:, i], depth[:, i + 1]], 1) if self.cfg.use_dgf else None
            pose, *lv, state = self.step(rgb_pair, depth_pair, imu[:, i], None if phi is None else phi[:, i], state,
                                         d, return_logvar=return_logvar)
            poses.append(pose)
            logvars += lv
        if return_logvar:
            return torch.stack(poses, 1), torch.stack(logvars, 1), state
        return torch.stack(poses, 1), state

    # ------------------------------------------------------------------ staged training
    def frontend_modules(self) -> list[nn.Module]:
        """RGB encoder, depth encoder (DGF), visual fusion, raw inertial encoder (where used)."""
        mods: list[nn.Module | None] = [self.rgb_encoder, self.depth_encoder, self.visual_fusion]
        mods.append(self.inertial_raw if self.uses_raw_inertial else None)
        return [m for m in mods if m is not None]

    def decoder_modules(self, decoder: str | None = None) -> list[nn.Module]:
        """The branches of ``decoder`` and the AGE encoder where that decoder uses it."""
        d = self._decoder(decoder)
        if d == "dual":
            mods: list[nn.Module | None] = [self.inertial_age, self.branch_rot, self.branch_trans]
        else:
            mods = [self.inertial_age if self.single_inertial == "age" else None, self.branch_single]
        return [m for m in mods if m is not None]

    def variance_parameters(self) -> Iterator[nn.Parameter]:
        """The uncertainty heads' parameters (trained by the NLL only; clipped apart from the rest)."""
        for b in (self.branch_rot, self.branch_trans, self.branch_single):
            if b is not None and b.logvar_head is not None:
                yield from b.logvar_head.parameters()

    def frontend_parameters(self) -> Iterator[nn.Parameter]:
        for m in self.frontend_modules():
            yield from m.parameters()

    def decoder_parameters(self, decoder: str | None = None) -> Iterator[nn.Parameter]:
        for m in self.decoder_modules(decoder):
            yield from m.parameters()

    def freeze_frontend(self, frozen: bool = True) -> None:
        """Stop gradients into the front-end and keep its BatchNorm statistics fixed (eval mode),
        also across later ``train()`` calls."""
        self._frontend_frozen = bool(frozen)
        for p in self.frontend_parameters():
            p.requires_grad_(not frozen)
        self.train(self.training)

    def train(self, mode: bool = True) -> "DBVIO":
        super().train(mode)
        if self._frontend_frozen:
            for m in self.frontend_modules():
                m.eval()
        return self
