"""Parameters and FLOPs per step of the DB-VIO network: ``python -m dbvio_train.model.profile``.

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` (matmul/conv/attention,
2 FLOPs per multiply-add; BatchNorm, activations and LSTM gate nonlinearities are not
counted) for one :meth:`DBVIO.step` at batch 1 in eval mode.  "params/step" leaves out the
branch a decoder does not use (all branches are built: stage 1 trains the single one).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from .config import ModelConfig
from .dbvio import DBVIO

PARTS = ("rgb_encoder", "depth_encoder", "visual_fusion", "inertial_raw", "inertial_age",
         "branch_rot", "branch_trans", "branch_single")


@dataclass(frozen=True)
class StepProfile:
    """Counts for one config and decoder: parameters and FLOPs, total and per part."""

    name: str
    decoder: str
    params: dict[str, int]
    flops: dict[str, int]

    @property
    def params_step(self) -> int:
        """Parameters used by one step of this decoder (the unused branch excluded)."""
        skip = {"branch_single"} if self.decoder == "dual" else {"branch_rot", "branch_trans"}
        return sum(v for k, v in self.params.items() if k not in skip)

    @property
    def flops_step(self) -> int:
        return sum(self.flops.values())


def _count(fn, *args) -> int:
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        fn(*args)
    return int(counter.get_total_flops())


def profile_step(cfg: ModelConfig, name: str = "", decoder: str | None = None) -> StepProfile:
    """Count parameters of every part and FLOPs of one step (batch 1, eval mode).

    Each part is counted on its own inputs; their sum is checked against one whole
    :meth:`DBVIO.step`, so the per-part numbers add up to what a step costs.
    """
    model = DBVIO(cfg).eval()
    decoder = model.default_decoder if decoder is None else decoder
    params = {p: sum(x.numel() for x in getattr(model, p).parameters())
              for p in PARTS if getattr(model, p) is not None}
    h, w, k1 = cfg.height, cfg.width, cfg.imu_samples
    rgb, depth = torch.zeros(1, 6, h, w), torch.zeros(1, 2, h, w) if cfg.use_dgf else None
    imu, phi = torch.zeros(1, k1, 6), torch.zeros(1, k1, 3)
    state = model.initial_state(1, decoder)
    with torch.no_grad():
        rgb_map = model.rgb_encoder(rgb)
        depth_map = model.depth_encoder(depth) if cfg.use_dgf else None
        f_v = model.visual_fusion(rgb_map, depth_map)
        f_rot, f_trans = model.encode_inertial(imu, phi)
    uses_age = cfg.use_age and (decoder == "dual" or model.single_inertial == "age")
    flops = {"rgb_encoder": _count(model.rgb_encoder, rgb), "visual_fusion": _count(model.visual_fusion, rgb_map, depth_map)}
    if decoder == "dual" or not uses_age:
        flops["inertial_raw"] = _count(model.inertial_raw, imu)
    if cfg.use_dgf:
        flops["depth_encoder"] = _count(model.depth_encoder, depth)
    if uses_age:
        flops["inertial_age"] = _count(model.inertial_age, torch.cat([imu, phi], -1))
    rot_branch = model.branch_rot if decoder == "dual" else model.branch_single
    prior = None
    if rot_branch.rotation_residual:
        with torch.no_grad():
            prior = model.rotation_prior(phi)
        flops["rot_prior"] = _count(model.rotation_prior, phi)
    if decoder == "dual":
        flops["branch_rot"] = _count(model.branch_rot, f_v, f_rot, *state[:2], prior)
        flops["branch_trans"] = _count(model.branch_trans, f_v, f_trans, *state[2:])
    else:
        f_single = f_rot if model.single_inertial == "age" else f_trans
        flops["branch_single"] = _count(model.branch_single, f_v, f_single, *state, prior)
    total = _count(model.step, rgb, depth, imu, phi, state, decoder)
    if total != sum(flops.values()):
        raise RuntimeError(f"per-part FLOPs {sum(flops.values())} do not add up to the step's {total}")
    return StepProfile(name or "custom", decoder, params, flops)


def format_table(profiles: list[StepProfile]) -> str:
    """Markdown table: one row per profile, M params and GFLOPs per step, then the parts."""
    lines = ["| config | decoder | params/step (M) | params total (M) | GFLOPs/step | largest parts (GFLOPs) |",
             "|---|---|---|---|---|---|"]
    for p in profiles:
        parts = ", ".join(f"{k} {v / 1e9:.3f}" for k, v in sorted(p.flops.items(), key=lambda kv: -kv[1])[:4])
        lines.append(f"| {p.name} | {p.decoder} | {p.params_step / 1e6:.2f} | {sum(p.params.values()) / 1e6:.2f} "
                     f"| {p.flops_step / 1e9:.3f} | {parts} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="*", default=["paper", "small"], choices=["paper", "small"])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    profiles = []
    for name in args.configs:
        cfg = getattr(ModelConfig, name)()
        for decoder in ("dual", "single"):
            profiles.append(profile_step(cfg, f"{name} {cfg.height}x{cfg.width} w{cfg.width_mult:g}", decoder))
    print(format_table(profiles))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
