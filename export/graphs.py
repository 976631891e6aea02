"""Which pieces of a ``DBVIO`` become which ONNX graph, with which tensor names.

One graph per piece, wired by tensor name (the runtime's manifest contract,
:mod:`dbvio_runtime.manifest`)::

    rgb_encoder    rgb_pair (B,6,H,W)                    -> rgb_features
    depth_encoder  depth_pair (B,2,H,W)                  -> depth_features      (DGF only)
    visual_fusion  rgb_features [, depth_features]       -> f_v
    inertial_raw   imu (B,k+1,6)                         -> f_raw
    inertial_age   imu_phi (B,k+1,9) = [imu, phi]        -> f_age               (AGE only)
    branch_rot     f_v, f_age|f_raw, h_rot, c_rot [, rot_prior (B,3)] -> rotvec, h_rot_out, c_rot_out
    branch_trans   f_v, f_raw, h_trans, c_trans          -> trans, h_trans_out, c_trans_out
    branch_single  f_v, f_age|f_raw, h_single, c_single [, rot_prior] -> pose, h_single_out, c_single_out

With ``ModelConfig.predict_uncertainty`` every branch graph has one more output, last:
``rotvec_logvar`` / ``trans_logvar`` / ``pose_logvar`` (B, 3 or 6), the predicted per-output
log-variances (:func:`logvar_outputs`; the manifest's ``uncertainty`` section names them).

``rot_prior`` (the AGE relative rotation, ``ModelConfig.age_rotation_prior``) is computed by
the runtime in NumPy (:func:`dbvio_runtime.imu.age_relative_rotation`).

A branch graph is CMF + one step of the stacked LSTM cells + the FC head, with the
recurrent state as explicit inputs and outputs.  The pair is channel-stacked before the
FlowNet encoder, so each pair is encoded once (features of a frame cannot be reused).
The inertial routing follows ``DBVIO.encode_inertial``: the rotation / single branch gets
the AGE feature when ``use_age``, the translation branch the raw one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dbvio_train.model import DBVIO


@dataclass
class GraphPiece:
    """A module to export, its tensor names, and example inputs (batch 2, dynamic)."""

    name: str
    module: nn.Module
    input_names: list[str]
    output_names: list[str]
    example_inputs: tuple[Tensor, ...]
    #: per input, the index of its batch axis (0, or 1 for (layers, B, hidden) states)
    batch_axes: list[int]
    #: (input name, output name) recurrent pairs
    states: list[tuple[str, str]]


class _VisualFusionGraph(nn.Module):
    def __init__(self, vf: nn.Module):
        super().__init__()
        self.vf = vf

    def forward(self, rgb_features: Tensor, depth_features: Tensor | None = None) -> Tensor:
        return self.vf(rgb_features, depth_features)


class _BranchGraph(nn.Module):
    """A branch with its uncertainty head: ``(out, h', c', logvar)`` (logvar last, so the pose and
    the state keep their positions)."""

    def __init__(self, branch: nn.Module):
        super().__init__()
        self.branch = branch
        self.rotation_residual = branch.rotation_residual

    def forward(self, f_v: Tensor, f_inertial: Tensor, h: Tensor, c: Tensor,
                rot_prior: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.branch(f_v, f_inertial, h, c, rot_prior, return_logvar=True)


def build_pieces(model: DBVIO, decoder: str | None = None, batch: int = 2, seed: int = 0) -> list[GraphPiece]:
    """The graph pieces of ``model`` (eval mode) in execution order."""
    model.eval()
    cfg = model.cfg
    if cfg.age_frame != "carried":
        from dbvio_runtime.errors import ExportError

        raise ExportError(f"ModelConfig.age_frame={cfg.age_frame!r} cannot be exported: the runtime integrates the "
                            "AGE attitude carried along the sequence ('carried'); 'window' is a study diagnostic")
    d = model._decoder(decoder)
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g)

    h, w, k1 = cfg.height, cfg.width, cfg.imu_samples
    pieces: list[GraphPiece] = []
    rgb_pair = rnd(batch, 6, h, w) * 0.3
    with torch.no_grad():
        rgb_map = model.rgb_encoder(rgb_pair)
    pieces.append(GraphPiece("rgb_encoder", model.rgb_encoder, ["rgb_pair"], ["rgb_features"], (rgb_pair,), [0], []))
    fusion_in: tuple[Tensor, ...] = (rnd(*rgb_map.shape),)
    fusion_names = ["rgb_features"]
    if model.depth_encoder is not None:
        depth_pair = rnd(batch, 2, h, w).abs().clamp(max=1.0)
        with torch.no_grad():
            depth_map = model.depth_encoder(depth_pair)
        pieces.append(GraphPiece("depth_encoder", model.depth_encoder, ["depth_pair"], ["depth_features"],
                                 (depth_pair,), [0], []))
        fusion_in += (rnd(*depth_map.shape),)
        fusion_names.append("depth_features")
    pieces.append(GraphPiece("visual_fusion", _VisualFusionGraph(model.visual_fusion), fusion_names, ["f_v"],
                             fusion_in, [0] * len(fusion_in), []))
    imu = torch.cat([rnd(batch, k1, 3) * 0.5, rnd(batch, k1, 3) * 2.0 + torch.tensor([0.0, 0.0, 9.81])], -1)
    pieces.append(GraphPiece("inertial_raw", model.inertial_raw, ["imu"], ["f_raw"], (imu,), [0], []))
    rot_feat = "f_raw"
    if model.inertial_age is not None:
        imu_phi = torch.cat([imu, rnd(batch, k1, 3)], -1)
        pieces.append(GraphPiece("inertial_age", model.inertial_age, ["imu_phi"], ["f_age"], (imu_phi,), [0], []))
        rot_feat = "f_age"

    layers, hidden = cfg.lstm_layers, cfg.hidden_size
    branches = [("branch_rot", model.branch_rot, rot_feat, "rotvec", "rot"),
                ("branch_trans", model.branch_trans, "f_raw", "trans", "trans")] if d == "dual" else \
               [("branch_single", model.branch_single, "f_age" if model.single_inertial == "age" else "f_raw",
                 "pose", "single")]
    for name, mod, feat, out, tag in branches:
        ex = (rnd(batch, cfg.visual_dim), rnd(batch, cfg.imu_dim),
              rnd(layers, batch, hidden) * 0.5, rnd(layers, batch, hidden) * 0.5)
        names, axes = ["f_v", feat, f"h_{tag}", f"c_{tag}"], [0, 0, 1, 1]
        if mod.rotation_residual:
            ex += (rnd(batch, 3) * 0.05,)
            names.append("rot_prior")
            axes.append(0)
        outs = [out, f"h_{tag}_out", f"c_{tag}_out"]
        if cfg.predict_uncertainty:
            mod, outs = _BranchGraph(mod), outs + [f"{out}_logvar"]
        pieces.append(GraphPiece(
            name, mod, names, outs, ex,
            axes, [(f"h_{tag}", f"h_{tag}_out"), (f"c_{tag}", f"c_{tag}_out")],
        ))
    return pieces


def pose_outputs(pieces: list[GraphPiece]) -> list[str]:
    """The tensors that make up ``[rotvec, trans]``, in order."""
    names = [p.output_names[0] for p in pieces if p.name.startswith("branch_")]
    return names


def logvar_outputs(pieces: list[GraphPiece]) -> list[str]:
    """The tensors that make up the log-variances of ``[rotvec, trans]`` in order (empty: no uncertainty heads)."""
    return [p.output_names[3] for p in pieces if p.name.startswith("branch_") and len(p.output_names) > 3]
