"""``dbvio-demo --peers``: the demo's table gains the VS-VIO and Open3D RGB-D rows, on the same held-out data.

Run after the demo proper, into the same folder (so it never disturbs the demo's own steps):

* **VS-VIO** (``vsvio``): :meth:`ModelConfig.vsvio` at the demo model's sizes, trained end to end
  on the demo's training sequences (rebuilt: the data is a pure function of plan and seed) for
  as many steps as DB-VIO's own stages got (``results.json: steps_per_stage``, without the
  ``no_db`` ablation stage) with the first stage's schedule spread over them, as
  :mod:`dbvio_train.study` trains it; exported to ``DIR/model_vsvio`` and run by the torch-free
  runtime on ``DIR/data/<seq>`` like every DB-VIO row.
* **Open3D RGB-D odometry** (``open3d_rgbd``): the peer of :mod:`dbvio_train.peers` with its
  documented parameters tuned on :data:`TUNING_SEQUENCES` training sequences (as ``dbvio-study``
  tunes it; its defaults, e.g. a 4 m depth cut-off, are an indoor camera's), run on the very folders ``dbvio-run`` reads (``load_peer_inputs``: the rendered
  depth0, or stereo depth from cam0/cam1 for ``--depth-source stereo``); skipped, with the
  reason recorded, where the ``study`` extra is not installed.

Both are added to ``results.json`` in the demo's per-method format (``peers`` says how they
were made) and the report gets a table with every row.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from dbvio_runtime.ort_cache import write_json_atomic
from dbvio_train.errors import ConfigError, TrainingError

PEER_LABELS = {"vsvio": "VS-VIO (concat, one LSTM)", "open3d_rgbd": "Open3D RGB-D odometry"}


def _plan(demo, quick: bool, preset: str):
    plans = getattr(demo, "PLANS", None)
    if isinstance(plans, dict) and (preset, bool(quick)) in plans:
        return plans[(preset, bool(quick))]
    if preset != "car":
        raise ConfigError(f"this demo has no {preset!r} plan")
    return demo.QUICK if quick else demo.FULL


def vsvio_config(cfg, steps: int):
    """The demo's training config turned into VS-VIO's: its model, one end-to-end stage of ``steps``."""
    from dbvio_train.model import ModelConfig
    from dbvio_train.study.presets import spread
    from dbvio_train.train.config import TrainConfig

    model = {"preset": cfg.model.get("preset", "small"), **ModelConfig.vsvio(cfg.model_config()).to_dict()}
    stage = dataclasses.replace(spread(cfg.stages[0], steps), name="vsvio", decoder="single", freeze_frontend=False)
    return TrainConfig.from_dict(dataclasses.replace(cfg, model=model, stages=(stage,)).to_dict())


#: training sequences a classical peer is tuned on before the held-out run (as ``dbvio-study`` does)
TUNING_SEQUENCES = 2


def run_peers(out: str | Path, quick: bool = False, seed: int = 0, preset: str = "car",
              progress: bool = True, peers: tuple[str, ...] = ("vsvio", "open3d_rgbd")) -> dict[str, Any]:
    """Add the peer rows to the demo in ``out`` (its ``results.json`` must exist, and says the depth
    source the demo used); returns the new results."""
    from dbvio_runtime.trajectory_io import read_tum
    from dbvio_train import demo
    from dbvio_train.train.config import load_config
    from dbvio_train.train.evaluate import evaluate_sequence
    from dbvio_train.train.loop import train

    out = Path(out)
    results = json.loads((out / "results.json").read_text())
    plan = demo.plan_for_depth(_plan(demo, quick, preset), results.get("depth_source", "rendered"))
    t0 = time.perf_counter()
    world = results.get("world", {})
    train_seqs, test_seqs = demo.make_datasets(plan, seed, progress, world.get("name", "default"),
                                               tuple(world.get("without", ())))
    if [s.name for s in test_seqs] != results["held_out_sequences"]:
        raise TrainingError(f"{out}: its held-out sequences {results['held_out_sequences']} are not this plan's "
                           f"{[s.name for s in test_seqs]} (another --preset / --quick / --seed?)")
    info: dict[str, Any] = {}
    scores: dict[str, dict[str, dict[str, Any]]] = {}
    if "vsvio" in peers:
        steps = int(sum(v for k, v in results["steps_per_stage"].items() if k != "no_db"))
        cfg = vsvio_config(load_config(demo.REPO_CONFIGS / plan.config), steps)
        t = time.perf_counter()
        res = train(cfg, out / "train_vsvio", train_sequences=train_seqs, progress=progress)
        from dbvio_export.to_onnx import export_model

        meta = {**json.loads((out / "model" / "manifest.json").read_text())["meta"],
                "checkpoint": str(res.checkpoint_path), "ablation": "vsvio"}
        export_model(res.model.eval(), out / "model_vsvio", meta=meta, decoder="single")
        per = {}
        for seq in test_seqs:
            tum = out / "trajectories" / "vsvio" / f"{seq.name}.runtime.tum.txt"
            tum.parent.mkdir(parents=True, exist_ok=True)
            demo.run_runtime(out / "model_vsvio", out / "data" / seq.name, tum)
            T = seq.T_world_cam[0] @ read_tum(tum).T_world_cam
            demo._write_trajectories(out / "trajectories" / "vsvio", seq.name, seq.times_s, T)
            per[seq.name] = evaluate_sequence(seq.T_world_cam, T, plan.lengths_m)
        scores["vsvio"] = per
        info["vsvio"] = {"steps": steps, "model_config": res.model.cfg.to_dict(), "wall_s": time.perf_counter() - t}
    if "open3d_rgbd" in peers:
        from dbvio_train.peers.base import PeerUnavailableError
        from dbvio_train.peers.inputs import load_peer_inputs
        from dbvio_train.peers.registry import peer_available, run_peer
        from dbvio_train.peers.tuning import training_cases, tune_peer

        t = time.perf_counter()
        try:
            peer_available("open3d_rgbd")
            # the fair set-up: its documented parameters tuned on training sequences only
            cases, lengths = training_cases(train_seqs, plan.lengths_m, TUNING_SEQUENCES)
            tuned = tune_peer("open3d_rgbd", cases, lengths)
            per = {}
            for seq in test_seqs:
                r = run_peer("open3d_rgbd", load_peer_inputs(out / "data" / seq.name), tuned.best_params)
                demo._write_trajectories(out / "trajectories" / "open3d_rgbd", seq.name, seq.times_s, r.T_world_cam)
                per[seq.name] = evaluate_sequence(seq.T_world_cam, r.T_world_cam, plan.lengths_m)
            scores["open3d_rgbd"] = per
            info["open3d_rgbd"] = {"params": tuned.best_params, "tuned_on": list(tuned.cases),
                                   "tuning_objective_t_rel_pct": tuned.best_objective, "tuning_trials": len(tuned.trials),
                                   "wall_s": time.perf_counter() - t}
        except PeerUnavailableError as e:
            info["open3d_rgbd"] = {"skipped": e.reason}
    for m, per in scores.items():
        results[m] = demo.method_entry(per)
    results["peers"] = {**results.get("peers", {}), **info, "wall_s": time.perf_counter() - t0}
    write_json_atomic(out / "results.json", results)
    table = _table(results)
    _append_report(out / "report.md", table, info)
    if progress:
        print(table)
    return results


def _table(results: dict[str, Any]) -> str:
    """Every method of ``results.json`` (demo rows, then the peers) in the demo's table format."""
    from dbvio_train.demo import METHOD_LABELS
    from dbvio_train.eval.tables import SequenceScores, results_table_markdown

    labels = {**METHOD_LABELS, **PEER_LABELS}
    rows = {labels.get(m, m): {s: SequenceScores(v["t_rel_pct"], v["r_rel_deg_per_km"], v["ate_rmse_m"],
                                                 v.get("ate_se3_rmse_m")) for s, v in r["per_sequence"].items()}
            for m, r in results.items() if isinstance(r, dict) and "per_sequence" in r and "t_rel_pct" in r}
    return results_table_markdown(rows, sequences=results["held_out_sequences"])


def _append_report(path: Path, table: str, info: dict[str, Any]) -> None:
    marker = "## With the peers (dbvio-demo --peers)"
    text = path.read_text() if path.is_file() else ""
    text = text.split(marker)[0].rstrip() + "\n\n"
    notes = [f"* `{k}`: {'skipped: ' + v['skipped'] if 'skipped' in v else _note(k, v)}" for k, v in info.items()]
    path.write_text(text + marker + "\n\n" + table + "\n" + "\n".join(notes) + "\n")


def _note(key: str, v: dict[str, Any]) -> str:
    if key == "vsvio":
        return (f"VS-VIO at the demo model's sizes, {v['steps']} steps end to end (as many as DB-VIO's stages), "
                f"run by the torch-free runtime ({v['wall_s']:.0f} s)")
    return (f"parameters tuned on {len(v.get('tuned_on', []))} training sequences ({v.get('params')}), "
            f"on the held-out folders dbvio-run reads ({v['wall_s']:.0f} s)")
