"""Experiment (issue 17, MAV translation): de-rotate each frame pair with the IMU before the encoders.

    python benchmarks/mav_derotate.py OUT [--no-warp] [--quick]

Why: at 64 x 128 a 20 Hz MAV step moves the image ~0.6 px by translation and ~1.6 px by rotation,
so the encoder must find a sub-pixel translation residual under a larger rotational flow.  The IMU
measures that rotation well (the AGE relative rotation: 0.02 deg median error per step), so the
previous frame (and its depth) can be warped by the infinite homography ``K R K^-1`` into the
current frame's orientation: what is left between the two images is parallax, i.e. translation.

This is a training-side probe, not the runtime: the warp is patched into ``DBVIO.encode_visual``
(``R`` from the window's AGE attitude ``phi``; in the stage that trains with the AGE input zeroed,
the warp still gets the true ``phi``), the model is trained on the default MAV demo's data, seeds and
schedule at the recorded run's fixed steps (882 / 483 / 483, as ``mav_hires_demo.py``), and scored in
torch on the held-out flights and four training ones (``mav_fit.scores``: path ratio, step-length
correlation, median step error; plus t_rel / ATE from ``evaluate_sequence``).  ``--no-warp`` is the
same script without the warp: the control of the same run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mav_fit import RECORDED_STEPS, scores  # noqa: E402

from dbvio_runtime.geometry import accumulate_poses, se3_exp_rt  # noqa: E402
from dbvio_train import demo  # noqa: E402
from dbvio_train.geometry_torch import so3_exp  # noqa: E402
from dbvio_train.model.dbvio import DBVIO  # noqa: E402
from dbvio_train.train import stage_run  # noqa: E402
from dbvio_train.train.config import load_config  # noqa: E402
from dbvio_train.train.evaluate import predict_relative_poses  # noqa: E402
from dbvio_train.train.loop import train  # noqa: E402

_REAL_PHI: list = [None]  # the batch's true phi while a training step runs


def pair_rotation(phi: torch.Tensor) -> torch.Tensor:
    """``phi (..., k+1, 3)`` AGE attitudes of a pair's IMU window -> ``(..., 3, 3)`` the pair's relative rotation
    (:meth:`DBVIO.rotation_prior`, as a matrix)."""
    flat = phi.float().reshape(-1, *phi.shape[-2:])
    return so3_exp(DBVIO.window_attitude(flat[:, [0, -1]])[:, -1]).reshape(*phi.shape[:-2], 3, 3)


def homography_grid(K: torch.Tensor, R: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``(B, h, w, 2)`` grid_sample grid: output pixel x' of frame t+1 reads frame t at ``K R K^-1 x'``.

    ``R (B, 3, 3)`` is the rotation of camera t+1 in camera t (the relative pose's), so a ray
    ``d'`` of camera t+1 is ``R d'`` in camera t; pixel centres at integers (OpenCV's convention).
    """
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)  # (hw, 3)
    H = K @ R @ torch.linalg.inv(K)  # (B, 3, 3)
    src = pix @ H.transpose(-1, -2)  # (B, hw, 3)
    uv = src[..., :2] / src[..., 2:].clamp_min(1e-6)
    gx = 2.0 * (uv[..., 0] + 0.5) / w - 1.0  # align_corners=False
    gy = 2.0 * (uv[..., 1] + 0.5) / h - 1.0
    return torch.stack([gx, gy], -1).reshape(-1, h, w, 2)


def install_warp(K: np.ndarray) -> None:
    Kt = torch.as_tensor(K, dtype=torch.float32)
    orig_forward, orig_encode = DBVIO.forward, DBVIO.encode_visual

    def forward(self, rgb, depth, imu, phi, state=None, decoder=None, return_logvar=False):
        src = _REAL_PHI[0] if _REAL_PHI[0] is not None else phi
        with torch.autocast(device_type=rgb.device.type, enabled=False):
            self._derot = pair_rotation(src)  # (B, L-1, 3, 3)
        self._derot_i = 0
        return orig_forward(self, rgb, depth, imu, phi, state=state, decoder=decoder, return_logvar=return_logvar)

    def encode_visual(self, rgb_pair, depth_pair=None):
        R = self._derot[:, self._derot_i]
        self._derot_i += 1
        h, w = rgb_pair.shape[-2:]
        with torch.autocast(device_type=rgb_pair.device.type, enabled=False):
            grid = homography_grid(Kt.to(rgb_pair.device), R.to(rgb_pair.device), h, w)
            prev = F.grid_sample(rgb_pair[:, :3].float(), grid, mode="bilinear", padding_mode="zeros",
                                 align_corners=False)
            rgb_pair = torch.cat([prev.to(rgb_pair.dtype), rgb_pair[:, 3:]], 1)
            if depth_pair is not None:
                dprev = F.grid_sample(depth_pair[:, :1].float(), grid, mode="nearest", padding_mode="zeros",
                                      align_corners=False)
                depth_pair = torch.cat([dprev.to(depth_pair.dtype), depth_pair[:, 1:]], 1)
        return orig_encode(self, rgb_pair, depth_pair)

    orig_step = stage_run.train_step

    def train_step(sr, batch):
        _REAL_PHI[0] = batch["phi"]
        try:
            return orig_step(sr, batch)
        finally:
            _REAL_PHI[0] = None

    DBVIO.forward, DBVIO.encode_visual, stage_run.train_step = forward, encode_visual, train_step


def check_warp(seq) -> dict:
    """The warp's sign on a real pair: de-rotating must shrink the photometric difference."""
    from dbvio_runtime.preprocess import preprocess_rgb

    phi = torch.as_tensor(seq.age_phi(10), dtype=torch.float32)  # (N-1, k+1, 3)
    out = {"raw": [], "warp": [], "warp_transposed": []}
    for i in range(50, len(seq.times_s) - 1, 25):
        a = torch.as_tensor(preprocess_rgb(seq.load_rgb(i), *seq.image_size))[None]
        b = torch.as_tensor(preprocess_rgb(seq.load_rgb(i + 1), *seq.image_size))[None]
        R = pair_rotation(phi[i:i + 1])
        h, w = a.shape[-2:]
        K = torch.as_tensor(seq.K, dtype=torch.float32)
        for key, RR in (("warp", R), ("warp_transposed", R.transpose(-1, -2))):
            wa = F.grid_sample(a, homography_grid(K, RR, h, w), align_corners=False)
            m = wa.abs().sum(1, keepdim=True) > 0
            out[key].append(float(((wa - b).abs() * m).sum() / m.sum() / 3))
        out["raw"].append(float((a - b).abs().mean()))
    return {k: float(np.mean(v)) for k, v in out.items()}


def run_probe(out: Path, install=None, quick: bool = False, extra: dict | None = None) -> dict:
    """Train the default MAV demo's model (fixed steps) with ``install()`` applied first (a patch of the
    model: the probe) and score it in torch; writes and returns ``out/results.json``."""
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    plan = demo.PLANS[("mav", quick)]
    train_seqs, test_seqs = demo.make_datasets(plan, 0, progress=False)
    t_data = time.perf_counter() - t0
    res: dict = {**(extra or {}), "commit": None, "warp_check": check_warp(test_seqs[0])}
    print("warp check (mean |prev - cur| over the valid pixels):", res["warp_check"], flush=True)
    if install is not None:
        install(train_seqs)
    cfg = load_config(demo.REPO_CONFIGS / plan.config)
    if not quick:
        cfg = replace(cfg, stages=tuple(replace(s, steps_per_epoch=max(1, round(RECORDED_STEPS[s.name] / s.epochs)))
                                        for s in cfg.stages))
    t = time.perf_counter()
    result = train(cfg, out / "train", train_sequences=train_seqs, progress=False)
    t_train = time.perf_counter() - t
    model = result.model.eval()
    from dbvio_train.train.checkpoint import git_commit
    from dbvio_train.train.evaluate import evaluate_sequence

    res["commit"] = git_commit()
    res["steps"] = {s.name: s.epochs * (s.steps_per_epoch or 0) for s in result.config.stages}
    res["sequences"] = {}
    picks = [train_seqs[i] for i in (0, 3, 6, 9) if i < len(train_seqs)] + list(test_seqs)
    for seq in picks:
        rel = predict_relative_poses(model, seq)
        r = {"split": "test" if seq in test_seqs else "train", **scores(seq, rel)}
        if r["split"] == "test":
            ev = evaluate_sequence(seq.T_world_cam, accumulate_poses(se3_exp_rt(rel), seq.T_world_cam[0]),
                                   plan.lengths_m)
            r.update({k: ev.get(k) for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")})
        res["sequences"][seq.name] = r
        print(seq.name, json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}),
              flush=True)
    test = [v for v in res["sequences"].values() if v["split"] == "test"]
    res["held_out_mean"] = {k: float(np.mean([v[k] for v in test if v.get(k) is not None]))
                            for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "path_ratio",
                                      "speed_correlation", "median_error_m") if any(k in v for v in test)}
    res["timings_s"] = {"data": t_data, "train": t_train, "total": time.perf_counter() - t0}
    print("held-out mean", json.dumps(res["held_out_mean"]), flush=True)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--no-warp", action="store_true")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    run_probe(Path(args.out), None if args.no_warp else (lambda seqs: install_warp(seqs[0].K)), args.quick,
              {"warp": not args.no_warp})


if __name__ == "__main__":
    main()
