"""Experiment (issue 17, MAV translation): can the translation LSTM learn to carry a velocity?

    python benchmarks/mav_tbptt.py CHECKPOINT OUT.json [--epochs 3] [--window 5] [--lr 1e-4]

Why: the classical VIO that resolves the MAV (GTSAM, 2.86 %) keeps a velocity in its state, built
from the IMU and many frames; the learned translation branch is only ever trained on windows of 5
pairs that start from a zero state, so nothing teaches it to keep one.  This fine-tunes the trained
model's translation branch (CMF_t + LSTM_t + FC_t; the front-end, inertial encoders and rotation
branch frozen, their features computed once) in two ways from the same weights, with the same
number of updates, learning rate and windows of ``--window`` pairs, batch 1:

* ``tbptt``: every training sequence walked start to end, the LSTM state carried (detached) from
  each window into the next -- truncated back-propagation through the whole flight;
* ``zero_state``: windows at random positions, each from a zero state (the demo's training).

Both are scored on the default MAV demo's three held-out sequences with the state carried over the
whole sequence (the runtime's protocol): the per-step translation statistics of ``mav_fit.scores``
(rotation from the unchanged rotation branch), t_rel / r_rel / ATE per sequence, and the step statistics
pooled over the three as the demo's ``per_step`` table pools them, before and after.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mav_fit import scores  # noqa: E402

from dbvio_train.data.windows import VioWindowDataset  # noqa: E402
from dbvio_train.demo import MAV_FULL, _render, dataset_specs  # noqa: E402
from dbvio_train.train.checkpoint import load_checkpoint  # noqa: E402


@torch.no_grad()
def features(model, seq) -> dict[str, torch.Tensor]:
    """Per pair: f_v, f_i_trans, the rotation branch's output (stream), and the translation label."""
    cfg = model.cfg
    pairs = VioWindowDataset([seq], seq_len=2, stride=1, k=cfg.imu_samples - 1, height=cfg.height, width=cfg.width,
                             use_depth=cfg.use_dgf, augment=False, depth_norm=cfg.depth_normalisation)
    fv, fi, rot = [], [], []
    h_r, c_r, _, _ = model.initial_state(1, "dual")
    for j in range(len(pairs)):
        it = pairs[j]
        rgb = torch.cat([it["rgb"][0], it["rgb"][1]], 0)[None]
        dep = torch.cat([it["depth"][0], it["depth"][1]], 0)[None] if cfg.use_dgf else None
        f_v = model.encode_visual(rgb, dep)
        f_rot, f_trans = model.encode_inertial(it["imu"][0][None], it["phi"][0][None])
        prior = model.rotation_prior(it["phi"][0][None]) if model.branch_rot.rotation_residual else None
        r, h_r, c_r = model.branch_rot(f_v, f_rot, h_r, c_r, prior)
        fv.append(f_v[0]), fi.append(f_trans[0]), rot.append(r[0])
    labels = torch.as_tensor(seq.relative_pose_labels(), dtype=torch.float32)
    return {"fv": torch.stack(fv), "fi": torch.stack(fi), "rot": torch.stack(rot), "trans": labels[:, 3:]}


def run_branch(branch, model, f: dict, a: int, b: int, state):
    h, c = state
    out = []
    for j in range(a, b):
        t, h, c = branch(f["fv"][j:j + 1], f["fi"][j:j + 1], h, c)
        out.append(t)
    return torch.cat(out), (h, c)


@torch.no_grad()
def evaluate(branch, model, seqs, feats, lengths_m=None) -> dict:
    """Per sequence: per-step translation statistics (and with ``lengths_m`` t_rel / r_rel / ATE); and
    ``pooled``: the statistics over all the sequences' steps, as the demo's ``per_step`` table pools them."""
    from dbvio_runtime.geometry import accumulate_poses, se3_exp_rt
    from dbvio_train.eval.per_step import translation_per_step
    from dbvio_train.train.evaluate import evaluate_sequence

    branch.eval()
    res, gt, est = {}, {}, {}
    for seq, f in zip(seqs, feats):
        n = f["fv"].shape[0]
        state = model.initial_state(1, "dual")[2:]
        t, _ = run_branch(branch, model, f, 0, n, state)
        rel = torch.cat([f["rot"], t], 1).double().numpy()
        res[seq.name] = scores(seq, rel)
        gt[seq.name], est[seq.name] = seq.T_world_cam, accumulate_poses(se3_exp_rt(rel), seq.T_world_cam[0])
        if lengths_m is not None:
            ev = evaluate_sequence(gt[seq.name], est[seq.name], lengths_m)
            res[seq.name].update({k: ev.get(k) for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m")})
    res["pooled"] = translation_per_step(gt, est)
    if lengths_m is not None:
        res["pooled"]["t_rel_pct_mean"] = float(np.mean([res[s.name]["t_rel_pct"] for s in seqs]))
        res["pooled"]["ate_rmse_m_mean"] = float(np.mean([res[s.name]["ate_rmse_m"] for s in seqs]))
    return res


def fine_tune(model, train_feats, mode: str, epochs: int, window: int, lr: float, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)  # the branch's dropout
    branch = copy.deepcopy(model.branch_trans)
    branch.train()
    opt = torch.optim.Adam(branch.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    zero = model.initial_state(1, "dual")[2:]
    for _ in range(epochs):
        if mode == "tbptt":
            for si in rng.permutation(len(train_feats)):
                f, state = train_feats[si], zero
                for a in range(0, f["fv"].shape[0] - window + 1, window):
                    pred, state = run_branch(branch, model, f, a, a + window, state)
                    loss = ((pred - f["trans"][a:a + window]) ** 2).sum(-1).mean()
                    opt.zero_grad(), loss.backward(), opt.step()
                    state = tuple(s.detach() for s in state)
        else:
            n_updates = sum(f["fv"].shape[0] // window for f in train_feats)
            for _ in range(n_updates):
                f = train_feats[int(rng.integers(len(train_feats)))]
                a = int(rng.integers(f["fv"].shape[0] - window + 1))
                pred, _ = run_branch(branch, model, f, a, a + window, zero)
                loss = ((pred - f["trans"][a:a + window]) ** 2).sum(-1).mean()
                opt.zero_grad(), loss.backward(), opt.step()
    return branch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0, help="order of the sequences / windows in the fine-tuning")
    args = ap.parse_args()
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    specs = dataset_specs(MAV_FULL, 0)
    train = [_render(MAV_FULL, f"train_{kw['preset']}_s{kw['seed']}", kw) for s, kw in specs if s == "train"]
    test = [_render(MAV_FULL, f"test_{kw['preset']}_s{kw['seed']}", kw) for s, kw in specs if s == "test"]
    train_feats = [features(model, s) for s in train]
    test_feats = [features(model, s) for s in test]
    print(f"features {time.perf_counter() - t0:.0f} s", flush=True)
    res = {"checkpoint": args.checkpoint, "epochs": args.epochs, "window": args.window, "lr": args.lr,
           "seed": args.seed,
           "before": evaluate(model.branch_trans, model, test, test_feats, MAV_FULL.lengths_m)}
    for mode in ("tbptt", "zero_state"):
        for p in model.branch_trans.parameters():
            p.requires_grad_(True)
        t = time.perf_counter()
        branch = fine_tune(model, train_feats, mode, args.epochs, args.window, args.lr, args.seed)
        res[mode] = evaluate(branch, model, test, test_feats, MAV_FULL.lengths_m)
        res[mode + "_train"] = evaluate(branch, model, train[::3], train_feats[::3])
        res[mode + "_s"] = time.perf_counter() - t
    for key in ("before", "tbptt", "zero_state"):
        v = res[key]
        print(key, {n: (round(x["path_ratio"], 2), round(x["speed_correlation"], 2), round(x["median_error_m"], 4),
                        round(x.get("t_rel_pct") or x.get("t_rel_pct_mean") or 0.0, 2)) for n, x in v.items()},
              flush=True)
    for key in ("tbptt_train", "zero_state_train"):
        print(key, {n: (round(x["path_ratio"], 2), round(x["speed_correlation"], 2)) for n, x in res[key].items()})
    res["wall_s"] = time.perf_counter() - t0
    Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
