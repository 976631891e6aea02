"""``study.json``, ``study.md`` and the plots of a study, from its finished runs.

Per run, a metric is the mean over the held-out sequences (the paper's "Ave." column); per row,
``mean`` and ``std`` are over the runs (seeds): the sample standard deviation (``ddof=1``), 0 for
one run.  A metric undefined on some sequence (t_rel on a run shorter than the shortest segment,
SE(3) ATE on a straight line) is None for that run and the row.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from dbvio_runtime.ort_cache import write_json_atomic
from dbvio_train.eval.tables import mean_or_none

from .presets import stage_dict
from .rows import METRICS, Row

LABELS = {"t_rel_pct": "t_rel (%)", "r_rel_deg_per_km": "r_rel (°/km)", "ate_rmse_m": "ATE (m)",
          "ate_se3_rmse_m": "ATE SE(3) (m)"}
DIGITS = {"t_rel_pct": 2, "r_rel_deg_per_km": 1, "ate_rmse_m": 2, "ate_se3_rmse_m": 2}


def summarise(values: list[float | None]) -> dict[str, Any]:
    """``{"mean", "std", "runs"}`` of per-run values (None where any run lacks the metric)."""
    if not values or any(v is None for v in values):
        return {"mean": None, "std": None, "runs": values}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0, "runs": [float(v) for v in a]}


def row_entry(row: Row, runs: list[dict]) -> dict[str, Any]:
    """One ``study.json`` row from its runs."""
    entry: dict[str, Any] = {"label": row.label, "kind": row.kind, "depth": row.depth,
                             "switches": dict(zip(("db", "dgf", "age"), row.switches)),
                             "model": row.model_overrides() if row.kind == "learned" else None}
    if row.same_as:
        entry["same_as"] = row.same_as
    skipped = [r["skipped"] for r in runs if "skipped" in r]
    if skipped:
        return {**entry, "skipped": skipped[0], **{m: summarise([]) for m in METRICS}, "steps": None, "wall_s": None}
    seqs = list(runs[0]["sequences"])
    for m in METRICS:
        entry[m] = summarise([mean_or_none([r["sequences"][s][m] for s in seqs]) for r in runs])
    entry["per_sequence"] = {s: {m: summarise([r["sequences"][s][m] for r in runs]) for m in METRICS} for s in seqs}
    steps = runs[0].get("steps") or {}
    entry["steps"] = int(sum(steps.values())) if steps else 0
    entry["steps_per_stage"] = steps
    # as they ran (None: every run was recorded before runs kept their stages)
    entry["stages"] = next((r["stages"] for r in runs if r.get("stages")), None)
    entry["wall_s"] = float(np.mean([r["wall_s"] for r in runs]))
    entry["frontend_wall_s"] = float(np.mean([r.get("frontend_wall_s", 0.0) for r in runs]))
    entry["seeds"] = [r.get("seed") for r in runs]
    if "diagnostics" in runs[0]:
        entry["diagnostics"] = runs[0]["diagnostics"]
    return entry


def _cell(s: dict[str, Any], digits: int) -> str:
    if s["mean"] is None:
        return "–"
    if len(s["runs"]) < 2:
        return f"{s['mean']:.{digits}f}"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def ablation_table(rows: dict[str, dict], keys: tuple[str, ...]) -> str:
    """The paper's ablation table: DB / DGF / AGE marks, then the Ave. metrics as mean ± std."""
    head = "| DB | DGF | AGE | " + " | ".join(LABELS[m] for m in METRICS) + " |"
    lines = [head, "|:-:|:-:|:-:|" + "---:|" * len(METRICS)]
    for k in keys:
        if k not in rows:
            continue
        r = rows[k]
        marks = ["✓" if r["switches"][s] else "✗" for s in ("db", "dgf", "age")]
        lines.append("| " + " | ".join(marks + [_cell(r[m], DIGITS[m]) for m in METRICS]) + " |")
    return "\n".join(lines) + "\n"


def rows_table(rows: dict[str, dict]) -> str:
    """Every row: label, key, Ave. metrics (mean ± std), steps, runs; skipped rows say why."""
    lines = ["| Method | key | " + " | ".join(LABELS[m] for m in METRICS) + " | steps | runs |",
             "|---|---|" + "---:|" * (len(METRICS) + 2)]
    notes = []
    for k, r in rows.items():
        if "skipped" in r:
            lines.append(f"| {r['label']} | `{k}` | " + " | ".join("–" for _ in METRICS) + " | – | skipped¹ |")
            notes.append(f"¹ `{k}`: {r['skipped']}")
            continue
        lines.append(f"| {r['label']} | `{k}` | " + " | ".join(_cell(r[m], DIGITS[m]) for m in METRICS)
                     + f" | {r['steps'] or '–'} | {len(r['t_rel_pct']['runs'])} |")
    return "\n".join(lines) + "\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")


def per_sequence_table(rows: dict[str, dict]) -> str:
    """The paper's per-sequence layout (means over the seeds), through the project's table writer."""
    from dbvio_train.eval.tables import SequenceScores, results_table_markdown

    results = {r["label"]: {s: SequenceScores(*(v[m]["mean"] for m in METRICS)) for s, v in r["per_sequence"].items()}
               for r in rows.values() if "per_sequence" in r}
    return results_table_markdown(results) if results else ""


def _seed0_trajectories(runner, key: str) -> dict[str, np.ndarray]:
    f = runner.out / "rows" / key / "trajectories.npz"
    if not f.is_file():
        return {}
    with np.load(f) as z:
        return {n: z[n] for n in z.files}


def _complete(gt: dict, seed0: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """The rows whose seed-0 run has every held-out sequence."""
    return {k: est for k, est in seed0.items() if est and all(n in est for n in gt)}


def rotation_per_step(gt: dict[str, np.ndarray], seed0: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Frame-to-frame rotation error of each row's seed-0 run, pooled over the held-out sequences,
    beside predicting no rotation (:mod:`dbvio_train.eval.per_step`).  Why: r_rel integrates these
    errors over 100-800 m; a row whose median step error is that of predicting no rotation has not
    learned the small rotations of straight driving, whatever its r_rel.  ``gt``: the held-out ground
    truth; ``seed0``: each row's seed-0 trajectories (:func:`_seed0_trajectories`)."""
    from dbvio_train.eval import per_step

    return {"predict_no_rotation": per_step.no_rotation_reference(gt),
            "rows": {k: per_step.rotation_per_step(gt, est) for k, est in _complete(gt, seed0).items()}}


def translation_per_step(gt: dict[str, np.ndarray], seed0: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Frame-to-frame translation of each row's seed-0 run (error, estimated over true path, speed
    correlation), beside predicting no translation.  Why: a row that regresses to a typical speed
    instead of measuring it (correlation near 0) can still score a moderate t_rel, most of all in a
    room whose size bounds the error."""
    from dbvio_train.eval import per_step

    return {"predict_no_translation": per_step.no_translation_reference(gt),
            "rows": {k: per_step.translation_per_step(gt, est) for k, est in _complete(gt, seed0).items()}}


def standing_still(gt: dict[str, np.ndarray], times: dict[str, np.ndarray],
                   seed0: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Each row's seed-0 estimate on the held-out segments where the ground truth moves < 1 cm/s
    (:mod:`dbvio_train.eval.static`: speed median / p95, the path it accumulates there), pooled over
    the sequences.  The study evaluates the torch models, so this is the network's own estimate,
    without the runtime's zero-velocity detector.  ``segments`` is None where nothing stands still."""
    from dbvio_train.eval.static import combine_static_motion, static_motion

    reference = combine_static_motion([static_motion(times[n], T, T) for n, T in gt.items()]).summary()
    rows = {k: combine_static_motion([static_motion(times[n], est[n], T) for n, T in gt.items()]).summary()
            for k, est in _complete(gt, seed0).items()}
    return {"segments": reference if reference["num_intervals"] else None, "rows": rows}


def standing_still_markdown(doc: dict[str, Any]) -> list[str]:
    st = doc.get("standing_still")
    if not st or not st["segments"]:
        return []
    seg = st["segments"]
    lines = ["## Standing still (seed 0)", "",
             f"The held-out segments where the ground truth moves < 1 cm/s ({seg['static_s']:.1f} s, "
             f"{seg['num_segments']} segments): each row's estimated speed there and the path it accumulates. The "
             "study runs the torch models: these are the networks' own estimates, without the runtime's zero-velocity "
             "detector.", "", "| row | speed median (m/s) | speed p95 (m/s) | path (m) |", "|---|---:|---:|---:|"]
    for k, r in st["rows"].items():
        lines.append(f"| {doc['rows'][k]['label']} (`{k}`) | {r['speed_median_m_s']:.3f} | {r['speed_p95_m_s']:.3f} | "
                     f"{r['path_m']:.2f} |")
    return lines + [""]


def per_step_markdown(doc: dict[str, Any]) -> str:
    from dbvio_train.eval.per_step import per_step_table

    rot, tr = doc["rotation_per_step"], doc["translation_per_step"]
    rows = {f"{doc['rows'][k]['label']} (`{k}`)": {"rotation": rot["rows"][k], "translation": tr["rows"][k]}
            for k in rot["rows"] if k in tr["rows"]}
    return per_step_table({"rotation": rot["predict_no_rotation"], "translation": tr["predict_no_translation"]},
                          rows)


def _plots(runner, rows: dict[str, dict], gt: dict[str, np.ndarray],
           seed0: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """Bars of t_rel / r_rel with the seeds' spread, and top views of seed 0 on each held-out sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dbvio_train.eval.plots import plot_trajectories_top_view

    out = runner.out / "plots"
    out.mkdir(parents=True, exist_ok=True)
    files = []
    done = {k: r for k, r in rows.items() if "skipped" not in r and r["t_rel_pct"]["mean"] is not None}
    if done:
        fig, axes = plt.subplots(1, 2, figsize=(12, 0.4 * len(done) + 1.5))
        for ax, m in zip(axes, ("t_rel_pct", "r_rel_deg_per_km")):
            keys = list(done)
            ax.barh(keys, [done[k][m]["mean"] for k in keys], xerr=[done[k][m]["std"] or 0 for k in keys],
                    color="tab:blue", alpha=0.8, capsize=3)
            ax.set_xscale("log")
            ax.invert_yaxis()
            ax.set_xlabel(LABELS[m] + " (mean ± std over seeds)")
        fig.suptitle(f"dbvio-study {runner.preset.name}: held-out average")
        fig.tight_layout()
        p = out / "rows_t_rel_r_rel.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
    own = {k: t for k, t in seed0.items() if not rows[k].get("same_as")}  # a row that is another's runs: drawn once
    for name, T_gt in gt.items():
        est = {k: t[name] for k, t in own.items() if name in t}
        if est:
            files.append(plot_trajectories_top_view(out / f"{name}_top_view.png", T_gt, est,
                                                    title=f"{name} (seed 0)"))
    return [str(Path(f).relative_to(runner.out)) for f in files]


def environment() -> dict[str, Any]:
    from dbvio_runtime import cpu

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": cpu.cpu_model(), "cpu_count": os.cpu_count(), "physical_cores": cpu.physical_cores(),
            "cpu_flags": cpu.reported_flags(), "python": platform.python_version(),
            "load_average_at_report": list(load) if load else None}


def write_report(runner, chosen: list[Row], runs: dict[str, list[dict]], seeds: int, wall_s: float,
                 argv: list[str]) -> dict[str, Any]:
    """Write ``study.json``, ``study.md`` and the plots; returns the json content."""
    rows = {r.key: row_entry(r, runs[r.key]) for r in chosen if r.key in runs}
    preset = runner.preset
    gt = runner.data.held_out_ground_truth()  # read once, as each row's seed-0 run, for the diagnostics and plots
    ran = ran_stages(rows)
    doc: dict[str, Any] = {
        "preset": preset.name, "commit": runner.commit, "seeds": seeds, "budget": runner.budget.to_dict(),
        "held_out_sequences": list(gt),
        "lengths_m": list(runner.data.plan.lengths_m), "config": preset.config_name,
        "stages": ran or {"frontend": stage_dict(runner.stage1), "row": stage_dict(runner.row_stage)},
        "stages_as": "ran" if ran else "planned (the config's epochs: these runs did not record theirs)",
        "wall_s_this_invocation": wall_s, "data_build_s": runner.data.build_s,
        "environment": environment(), "command": "dbvio-study " + " ".join(argv), "rows": rows,
    }
    seed0 = {k: _seed0_trajectories(runner, r.get("same_as") or k) for k, r in rows.items()}
    doc["rotation_per_step"] = rotation_per_step(gt, seed0)
    doc["translation_per_step"] = translation_per_step(gt, seed0)
    doc["standing_still"] = standing_still(gt, runner.data.held_out_times(), seed0)
    doc["plots"] = _plots(runner, rows, gt, seed0)
    write_json_atomic(runner.out / "study.json", doc)
    (runner.out / "study.md").write_text(markdown(doc, preset.paper_table))
    return doc


def ran_stages(rows: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """The front-end and row stages as the learned rows ran them (epochs fitted to the data), from
    the first row whose runs recorded them; None when none did."""
    for entry in rows.values():
        st = entry.get("stages")
        if st and "row" in st:
            return st
    return None


def markdown(doc: dict[str, Any], paper_table: tuple[str, ...]) -> str:
    b, env = doc["budget"], doc["environment"]
    lines = [
        f"# dbvio-study `{doc['preset']}`",
        "",
        f"`{doc['command']}` at commit `{doc['commit'] or 'unknown'}`; {doc['seeds']} seed(s); budget "
        f"`{b['name']}`: {b['frontend_steps']} stage-1 steps per front-end, {b['row_steps']} decoder steps per row "
        f"(VS-VIO: their sum, end to end). Held-out: {', '.join(doc['held_out_sequences'])}; t_rel / r_rel over "
        f"{', '.join(f'{x:g}' for x in doc['lengths_m'])} m; ATE RMSE unaligned and SE(3)-aligned (evo's --align). "
        "Cells: mean ± std over seeds (sample std); classical rows ran once.",
        f"Machine: {env['cpu']} ({env['cpu_count']} CPUs; load average at report {env['load_average_at_report']}). "
        f"Wall time of this invocation {doc['wall_s_this_invocation']:.0f} s (finished rows are read back, not rerun).",
        "",
        "## The paper's ablation",
        "",
        ablation_table(doc["rows"], paper_table),
        "## Every row",
        "",
        rows_table(doc["rows"]),
        "## Per held-out sequence (means over seeds)",
        "",
        per_sequence_table(doc["rows"]),
    ]
    if doc.get("rotation_per_step", {}).get("rows") and "translation_per_step" in doc:
        lines += ["## Per step (seed 0)", "",
                  "Frame-to-frame errors pooled over the held-out sequences (`dbvio_train.eval.per_step`): the "
                  "RPE (1 frame) rotation and translation errors, the estimated over the true path, and the "
                  "correlation of the estimated step lengths with the true ones (near 0: the row outputs a typical "
                  "speed instead of measuring it), beside predicting no rotation / no translation. r_rel and t_rel "
                  "integrate these errors.", "", per_step_markdown(doc)]
    lines += standing_still_markdown(doc)
    lines += [f"![{Path(p).stem}]({p})" for p in doc.get("plots", [])]
    return "\n".join(lines) + "\n"
