"""The classical peers on the demo's held-out sequences at 64x128 and 256x512 (issue 16), tuned on training
sequences only; writes ``benchmarks/results/peers-demo-heldout.{json,md}`` (``--preset mav``:
``peers-demo-mav-heldout``).

Per resolution: two of the demo's training sequences (car: a car drive and a KITTI-replay window; mav:
a generated flight and a V1_02 replay window; the middle of the speed-randomised range) are rendered
at that resolution; each peer's parameters are
tuned on them (:func:`dbvio_train.peers.tune_peer`; ``gtsam_vio`` on top of the better-tuned RGB-D
odometry); then every peer runs on the demo's four held-out sequences (the same motion, scene,
IMU noise and bias as ``dbvio-demo``) rendered at that resolution, scored with the demo's metrics
(t_rel / r_rel over the preset's lengths -- car 100-800 m, mav 20-110 m -- ATE unaligned and SE(3)-aligned).

    python -m benchmarks.peers [--preset car|mav] [--quick] [--out benchmarks/results] [--depth stereo]

``--depth stereo``: every sequence renders a right camera 0.54 m away and the peers get the runtime's
SGBM depth of the pair (the car demo's default depth source) instead of the rendered depth; the
results go to ``...-heldout-stereo.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


#: per preset: the two kinds of training sequence the peers are tuned on, and the tuning lengths (m)
_TUNING = {"car": (("car", "kitti_replay"), (50.0, 100.0, 150.0, 200.0)),
           "mav": (("mav_flight", "euroc_replay"), (10.0, 20.0, 30.0))}


def _specs(quick: bool, preset: str = "car"):
    from dbvio_train.demo import PLANS, dataset_specs

    plan = PLANS[(preset, False)]
    specs = dataset_specs(plan)
    train = [kw for split, kw in specs if split == "train"]
    test = [kw for split, kw in specs if split == "test"]
    tune_specs = []
    for kind in _TUNING[preset][0]:
        of_kind = [kw for kw in train if kw["preset"] == kind]
        tune_specs.append(of_kind[len(of_kind) // 2])
    if quick:
        tune_specs, test = tune_specs[:1], test[:1]
        tune_specs = [{**tune_specs[0], "seconds": 8.0}]
        test = [{**test[0], "seconds": 12.0}]
    return plan, tune_specs, test


def _make(plan, kw: dict, split: str, h: int, w: int, depth: str = "rendered"):
    from dbvio_train.data.synthetic import make_sequence
    from dbvio_train.demo import STEREO_BASELINE_M, _noise  # the demo's per-seed IMU bias and stereo rig

    stereo = {"stereo_baseline_m": STEREO_BASELINE_M, "stereo_depth": True} if depth == "stereo" else {}
    return make_sequence(height=h, width=w, noise=_noise(kw["seed"], plan.acc_bias_m_s2),
                         name=f"{split}_{kw['preset']}_s{kw['seed']}", **kw, **stereo)


def _summary(s: dict[str, Any]) -> dict[str, Any]:
    return {k: s[k] for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m", "num_segments", "failed")}


def run(quick: bool, out: Path, resolutions: list[tuple[int, int]], preset: str = "car",
        skip: tuple[str, ...] = (), depth: str = "rendered") -> dict[str, Any]:
    """``skip``: visual peers (``rgbd_pnp``, ``open3d_rgbd``) left out, recorded as skipped (one that
    diverges at a resolution costs the most time there); ``gtsam_vio`` builds on the other."""
    from dbvio_train.demo import _environment
    from dbvio_train.peers import PeerUnavailableError, TuningCase, peer_inputs_from_sequence, run_peer, tune_peer
    from dbvio_train.peers import score_trajectory
    from dbvio_train.train.checkpoint import git_commit

    plan, tune_specs, test_specs = _specs(quick, preset)
    tune_lengths = (10.0, 20.0, 40.0) if quick else _TUNING[preset][1]
    lengths = (20.0, 40.0, 60.0) if quick else plan.lengths_m
    res: dict[str, Any] = {"commit": git_commit() or "", "environment": _environment(), "quick": quick,
                           "preset": preset, "skipped": sorted(skip), "depth": depth,
                           "tuning_sequences": [f"train_{k['preset']}_s{k['seed']}" for k in tune_specs],
                           "tuning_lengths_m": tune_lengths, "lengths_m": list(lengths), "resolutions": {}}
    t_all = time.perf_counter()
    for h, w in resolutions:
        key = f"{h}x{w}"
        r: dict[str, Any] = {"tuning": {}, "held_out": {}}
        t0 = time.perf_counter()
        cases = []
        for kw in tune_specs:
            s = _make(plan, kw, "train", h, w, depth)
            cases.append(TuningCase(peer_inputs_from_sequence(s), s.T_world_cam))
        tuned: dict[str, dict] = {}
        for peer in ("rgbd_pnp", "open3d_rgbd"):
            if peer in skip:
                r["tuning"][peer] = {"skipped": "left out by --skip"}
                continue
            try:
                tr = tune_peer(peer, cases, tune_lengths, progress=lambda m: print(f"[{key}] {m}", flush=True))
            except PeerUnavailableError as e:
                r["tuning"][peer] = {"skipped": e.reason}
                continue
            tuned[peer] = tr.best_params
            r["tuning"][peer] = {"best_params": tr.best_params, "best_mean_t_rel_pct": tr.best_objective,
                                 "trials": tr.trials}
        front = min(tuned, key=lambda p: r["tuning"][p]["best_mean_t_rel_pct"])
        tr = tune_peer("gtsam_vio", cases, tune_lengths, base={"visual_peer": front, "visual_params": tuned[front]},
                       progress=lambda m: print(f"[{key}] {m}", flush=True))
        tuned["gtsam_vio"] = tr.best_params
        r["tuning"]["gtsam_vio"] = {"best_params": tr.best_params, "best_mean_t_rel_pct": tr.best_objective,
                                    "trials": tr.trials}
        r["tuning_wall_s"] = time.perf_counter() - t0
        del cases
        for kw in test_specs:
            seq = _make(plan, kw, "test", h, w, depth)
            inputs = peer_inputs_from_sequence(seq)
            per: dict[str, Any] = {}
            visual = {}
            for peer in ("imu_dead_reckoning", "rgbd_pnp", "open3d_rgbd", "gtsam_vio"):
                if peer != "imu_dead_reckoning" and peer not in tuned:
                    per[peer] = {"skipped": r["tuning"][peer]["skipped"]}
                    continue
                extra = {"visual": visual[front]} if peer == "gtsam_vio" and front in visual else {}
                t = time.perf_counter()
                out_r = run_peer(peer, inputs, tuned.get(peer), **extra)
                wall = time.perf_counter() - t
                visual[peer] = out_r
                sc = _summary(score_trajectory(seq.T_world_cam, out_r.T_world_cam, lengths))
                sc["wall_s"] = wall
                sc["steps_failed"] = out_r.diagnostics.get("steps_failed", out_r.diagnostics.get("visual_steps_failed"))
                if peer == "gtsam_vio":
                    sc["smoothed"] = _summary(score_trajectory(seq.T_world_cam,
                                                               out_r.diagnostics["T_world_cam_smoothed"], lengths))
                per[peer] = sc
                print(f"[{key}] {seq.name} {peer}: t_rel {sc['t_rel_pct']} r_rel {sc['r_rel_deg_per_km']} "
                      f"ATE {sc['ate_rmse_m']} ({wall:.1f} s)", flush=True)
            r["held_out"][seq.name] = per
        for peer in ("imu_dead_reckoning", "rgbd_pnp", "open3d_rgbd", "gtsam_vio"):
            rows = [v[peer] for v in r["held_out"].values() if "skipped" not in v[peer]]
            if rows:
                r.setdefault("mean", {})[peer] = {m: (float(np.mean([x[m] for x in rows]))
                                                      if all(x[m] is not None for x in rows) else None)
                                                  for m in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m",
                                                            "ate_se3_rmse_m")}
        r["wall_s"] = time.perf_counter() - t0
        r["gtsam_front_end"] = front
        res["resolutions"][key] = r
    res["wall_s"] = time.perf_counter() - t_all
    return res


def _fmt(v, d):
    return "fail" if v is None else f"{v:.{d}f}"


def markdown(res: dict[str, Any]) -> str:
    lines = [f"# Classical peers on the {res.get('preset', 'car')} demo's held-out sequences (commit `{res['commit']}`)", "",
             f"Machine: {res['environment']['cpu']}, {res['environment']['cpu_count']} CPUs (shared with other jobs). "
             f"Depth: {res.get('depth', 'rendered')}. "
             f"Tuned on {', '.join(res['tuning_sequences'])} only. t_rel (%) / r_rel (deg/km) over "
             f"{', '.join(f'{x:g}' for x in res['lengths_m'])} m; ATE (m) unaligned / SE(3)-aligned.", ""]
    for key, r in res["resolutions"].items():
        seqs = list(r["held_out"])
        lines += [f"## {key} (gtsam_vio front-end: {r['gtsam_front_end']})", "",
                  "| peer | " + " | ".join(f"{s} t_rel / r_rel / ATE" for s in seqs) + " | mean t_rel | mean r_rel | "
                  "mean ATE | mean ATE SE(3) |", "|---|" + "---:|" * (len(seqs) + 4)]
        for peer in ("imu_dead_reckoning", "rgbd_pnp", "open3d_rgbd", "gtsam_vio"):
            cells = []
            for s in seqs:
                x = r["held_out"][s][peer]
                cells.append("skipped" if "skipped" in x else
                             f"{_fmt(x['t_rel_pct'], 2)} / {_fmt(x['r_rel_deg_per_km'], 1)} / {_fmt(x['ate_rmse_m'], 2)}")
            m = r.get("mean", {}).get(peer)
            mc = (["skipped"] * 4 if m is None else
                  [_fmt(m["t_rel_pct"], 2), _fmt(m["r_rel_deg_per_km"], 1), _fmt(m["ate_rmse_m"], 2),
                   _fmt(m["ate_se3_rmse_m"], 2)])
            lines.append(f"| {peer} | " + " | ".join(cells + mc) + " |")
        lines += ["", "Tuned parameters (changed from the defaults):", ""]
        for peer, t in r["tuning"].items():
            if "skipped" in t:
                lines.append(f"- {peer}: skipped ({t['skipped']})")
                continue
            changed = {k: v for tr in t["trials"] for k, v in tr["params"].items() if t["best_params"].get(k) == v}
            lines.append(f"- {peer}: mean training t_rel {t['best_mean_t_rel_pct']:.2f} %, {changed or 'defaults'}")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one short tuning and one short held-out sequence")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    ap.add_argument("--resolutions", default="64x128,256x512")
    ap.add_argument("--preset", choices=tuple(_TUNING), default="car")
    ap.add_argument("--skip", nargs="+", default=[], choices=("rgbd_pnp", "open3d_rgbd"),
                    help="leave these visual peers out (recorded as skipped); at least one must stay")
    ap.add_argument("--depth", choices=("rendered", "stereo"), default="rendered",
                    help="the peers' depth: rendered (exact) or the runtime's stereo depth of a right camera")
    a = ap.parse_args(argv)
    if len(set(a.skip)) == 2:
        ap.error("--skip: gtsam_vio needs one visual peer")
    resolutions = [tuple(int(v) for v in r.split("x")) for r in a.resolutions.split(",")]
    res = run(a.quick, a.out, resolutions, a.preset, tuple(a.skip), a.depth)
    stem = (("peers-demo-heldout" if a.preset == "car" else f"peers-demo-{a.preset}-heldout")
            + ("-stereo" if a.depth == "stereo" else "") + ("-quick" if a.quick else ""))
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{stem}.json").write_text(json.dumps(res, indent=1, default=str))
    (a.out / f"{stem}.md").write_text(markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
