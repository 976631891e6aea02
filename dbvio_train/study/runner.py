"""Run a study: data once per depth source, one front-end per (depth, seed), each row's decoder on it.

Layout of ``DIR`` (everything a resumed study reads back)::

    study_plan.json                      preset, budget, seeds asked (a resume must match the budget)
    frontends/<fe>/seed<k>/              stage-1 training (checkpoints/final.pt), frontend.json
    rows/<key>/seed<k>/                  the row's decoder training (vsvio: its whole training)
    rows/<key>/seed<k>.json              the finished run: per-sequence metrics, steps, wall time
    rows/<key>/run.json                  a classical row's single run (or why it was skipped)
    rows/<key>/trajectories.npz          seed 0's / the run's held-out trajectories (plots)

A run's JSON is written last and atomically, so a study killed at any point resumes at the
first unfinished run; an interrupted training resumes from its ``last.pt`` (the trainer's exact
resume).  Evaluation is the torch model over the whole held-out sequence from its true first pose
(:func:`dbvio_train.train.evaluate.predict_sequence`; the runtime reproduces it to 1e-4).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from dbvio_runtime.ort_cache import write_json_atomic
from dbvio_train.errors import DbvioTrainError

from .presets import Budget, StudyPreset, spread, stage_dict
from .rows import METRICS, MONO_DEPTH, Row

FRONTEND_SCAFFOLD = {"use_db": True, "use_age": True, "age_rotation_prior": False, "predict_uncertainty": False}


class StudyError(DbvioTrainError):
    """A study cannot go on: a resumed folder from another budget / preset, a failed row."""


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, obj)


class StudyData:
    """The preset's sequences per depth source, built on first use; one source in memory at a time.

    The held-out ground truth (the same trajectories whatever the depth) is kept in
    ``DIR/held_out_ground_truth.npz`` and its frame times in ``DIR/held_out_times.npz``, so a study
    whose runs are all finished reports without rendering anything.
    """

    def __init__(self, preset: StudyPreset, progress: bool, out: Path):
        self.preset, self.plan, self.progress = preset, preset.plan(), progress
        self._key: str | None = None
        self._data: tuple[list, list] | None = None
        self.build_s: dict[str, float] = {}
        self.gt_path = out / "held_out_ground_truth.npz"
        self.times_path = out / "held_out_times.npz"

    def held_out_ground_truth(self) -> dict[str, np.ndarray]:
        """``{sequence name: T_world_cam (N, 4, 4)}`` of the held-out sequences, in their order."""
        return self._held_out(self.gt_path)

    def held_out_times(self) -> dict[str, np.ndarray]:
        """``{sequence name: frame times (N,) s}`` of the held-out sequences (a folder recorded before
        this file existed builds the data once to write it)."""
        return self._held_out(self.times_path)

    def _held_out(self, path: Path) -> dict[str, np.ndarray]:
        if not path.is_file():
            self._key = None  # build again: the file is written when the data is built
            self.get("rendered")
        with np.load(path) as z:
            return {k: z[k] for k in z.files}

    def get(self, depth: str) -> tuple[list, list]:
        """``(train, held_out)`` sequences with ``depth`` as their depth."""
        if self._key != depth:
            from dbvio_train.demo import make_datasets

            self._data = None  # drop the previous source's frames first
            t = time.perf_counter()
            plan, kw = self.plan, {}
            if depth == "stereo":
                plan = dataclasses.replace(plan, stereo_baseline_m=self.preset.stereo_baseline_m)
            elif depth == "mono":
                kw = {"depth_degradation": MONO_DEPTH}
            elif depth != "rendered":
                raise StudyError(f"unknown depth source {depth!r}")
            self._data = make_datasets(plan, progress=self.progress, **kw)
            self._key = depth
            self.build_s[depth] = time.perf_counter() - t
            for path, field in ((self.gt_path, "T_world_cam"), (self.times_path, "times_s")):
                if not path.is_file():
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_suffix(".tmp.npz")
                    np.savez_compressed(tmp, **{q.name: getattr(q, field) for q in self._data[1]})
                    tmp.replace(path)
        assert self._data is not None
        return self._data


def _train_config(base, model: dict[str, Any], stages: tuple, seed: int, init_frontend: Path | None = None):
    from dbvio_train.train.config import TrainConfig

    cfg = dataclasses.replace(base, model={**base.model, **model}, stages=stages, seed=int(base.seed) + int(seed),
                              init_frontend=None if init_frontend is None else str(init_frontend),
                              val_every_epochs=0)
    return TrainConfig.from_dict(cfg.to_dict())  # validated as a file would be


def _train(cfg, out: Path, train_seqs: list, progress: bool):
    """Train into ``out``, resuming an interrupted run from its last checkpoint."""
    from dbvio_train.train.loop import train

    last = out / "checkpoints" / "last.pt"
    return train(cfg, out, train_sequences=train_seqs, progress=progress, resume=last.is_file())


def check_steps(what: str, done: int, wanted: int) -> None:
    """Warn when a training ran fewer steps than the budget asked: an epoch holds at most one pass over the
    training windows, so a budget above ``epochs x batches per pass`` is silently capped (the table's
    ``steps`` column has the real count; this says so where it happens)."""
    if done < wanted:
        import warnings

        warnings.warn(f"{what}: ran {done} of the budget's {wanted} steps (each epoch is capped at one pass over "
                      "the training windows); the row records the steps it ran", RuntimeWarning, stacklevel=2)


def batches_per_pass(cfg, train_seqs: list) -> int:
    """Batches in one pass over the training windows of ``train_seqs``: what an epoch can hold."""
    from dbvio_train.data.windows import window_starts

    windows = sum(len(window_starts(len(s), cfg.seq_len, cfg.data.stride)) for s in train_seqs)
    return max(1, math.ceil(windows / cfg.batch_size))


def steps_done(result) -> int:
    """Optimiser steps a finished training ran: its checkpoint's count (the metrics log keeps only
    every ``log_every_steps``-th step)."""
    from dbvio_train.train.checkpoint import load_checkpoint_dict

    return int(load_checkpoint_dict(result.checkpoint_path)["step"])


def evaluate_model(model, test_seqs: list, lengths_m: tuple[float, ...]) -> tuple[dict, dict]:
    """Per held-out sequence metrics and trajectories of a trained model (its default decoder)."""
    from dbvio_train.train.evaluate import predict_sequence

    metrics, trajs = {}, {}
    for seq in test_seqs:
        T = predict_sequence(model, seq)
        metrics[seq.name] = score(seq.T_world_cam, T, lengths_m)
        trajs[seq.name] = T
    return metrics, trajs


def score(T_gt: np.ndarray, T_est: np.ndarray, lengths_m: tuple[float, ...]) -> dict[str, Any]:
    """The study's four numbers (and the KITTI segment count) of one trajectory."""
    from dbvio_train.train.evaluate import evaluate_sequence

    m = evaluate_sequence(T_gt, T_est, lengths_m)
    return {k: m.get(k) for k in (*METRICS, "num_segments")}


class StudyRunner:
    """One study folder: what is done is read back, what is not is trained, run and written."""

    def __init__(self, preset: StudyPreset, out: str | Path, budget: Budget, progress: bool = True):
        from dbvio_train.train.checkpoint import git_commit

        self.preset, self.out, self.budget, self.progress = preset, Path(out), budget, progress
        self.base = preset.train_config()
        #: the planned stages (the config's epochs); a training runs them refitted to the data
        #: (:meth:`fitted_stages`), with more epochs where one pass cannot hold the budget's steps
        self.stage1, self.row_stage = preset.stages(budget)
        self.data = StudyData(preset, progress, self.out)
        self.commit = git_commit() or ""
        self._per_pass: dict[str, int] = {}
        self._check_plan()

    # ------------------------------------------------------------------ bookkeeping
    def _check_plan(self) -> None:
        path = self.out / "study_plan.json"
        plan = {"preset": self.preset.name, "budget": self.budget.to_dict(), "config": self.preset.config_name}
        if path.is_file():
            old = json.loads(path.read_text())
            if {k: old.get(k) for k in plan} != plan:
                raise StudyError(f"{self.out} holds a study of {old.get('preset')!r} with budget {old.get('budget')}; "
                                 f"this one is {plan['preset']!r} with {plan['budget']}: equal budgets are the point "
                                 "of a study, use another --out")
        else:
            _write_json(path, plan)

    def run_path(self, key: str, seed: int | None) -> Path:
        return self.out / "rows" / key / ("run.json" if seed is None else f"seed{seed}.json")

    def done(self, key: str, seed: int | None) -> dict | None:
        p = self.run_path(key, seed)
        return json.loads(p.read_text()) if p.is_file() else None

    def _save_trajectories(self, key: str, trajs: dict[str, np.ndarray]) -> None:
        path = self.out / "rows" / key / "trajectories.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{k: v.astype(np.float64) for k, v in trajs.items()})
        tmp.replace(path)

    def _log(self, msg: str) -> None:
        if self.progress:
            print(f"[dbvio-study] {msg}", flush=True)

    def per_pass(self, depth: str) -> int:
        """:func:`batches_per_pass` of the training sequences with ``depth`` (counted once per runner)."""
        if depth not in self._per_pass:
            self._per_pass[depth] = batches_per_pass(self.base, self.data.get(depth)[0])
        return self._per_pass[depth]

    def fitted_stages(self, depth: str) -> tuple[Any, Any]:
        """``(stage 1, row stage)`` with the budget's steps, as many epochs as the training data with
        ``depth`` needs to hold them."""
        return self.preset.stages(self.budget, self.per_pass(depth))

    # ------------------------------------------------------------------ learned rows
    def frontend(self, fe: str, depth: str, dgf: bool, seed: int) -> tuple[Path, dict]:
        """The stage-1 checkpoint of front-end ``fe`` for ``seed`` (trained once, read back after)."""
        out = self.out / "frontends" / fe / f"seed{seed}"
        info_path = out / "frontend.json"
        final = out / "checkpoints" / "final.pt"
        if info_path.is_file() and final.is_file():
            return final, json.loads(info_path.read_text())
        train_seqs, _ = self.data.get(depth)
        stage1, _ = self.fitted_stages(depth)
        cfg = _train_config(self.base, {**FRONTEND_SCAFFOLD, "use_dgf": dgf}, (stage1,), seed)
        self._log(f"front-end {fe} seed {seed}: {self.budget.frontend_steps} steps in {stage1.epochs} epochs")
        t = time.perf_counter()
        res = _train(cfg, out, train_seqs, self.progress)
        done = steps_done(res)  # reads the checkpoint: once
        check_steps(f"front-end {fe} seed {seed}", done, stage1.epochs * stage1.steps_per_epoch)
        info = {"frontend": fe, "seed": seed, "steps": done,
                "wall_s": time.perf_counter() - t, "commit": self.commit}
        _write_json(info_path, info)
        return res.checkpoint_path, info

    def learned_run(self, row: Row, seed: int) -> dict:
        """Train and evaluate ``row`` for ``seed`` (or read it back)."""
        if (done := self.done(row.key, seed)) is not None:
            return done
        if row.kind == "vsvio":
            return self._vsvio_run(row, seed)
        train_seqs, test_seqs = self.data.get(row.depth)
        dgf = row.switches[1]
        fe_path, fe_info = self.frontend(row.frontend, row.depth, dgf, seed)
        overrides = row.model_overrides()
        stage1, row_stage = self.fitted_stages(row.depth)
        stage = dataclasses.replace(row_stage, decoder="dual" if overrides["use_db"] else "single",
                                    age_init=row.age_init, use_age=row.attitude_input)
        cfg = _train_config(self.base, overrides, (stage,), seed, init_frontend=fe_path)
        self._log(f"row {row.key} seed {seed}: {self.budget.row_steps} decoder steps in {stage.epochs} epochs on "
                  f"front-end {row.frontend}")
        t = time.perf_counter()
        res = _train(cfg, self.out / "rows" / row.key / f"seed{seed}", train_seqs, self.progress)
        train_s = time.perf_counter() - t
        done = steps_done(res)
        check_steps(f"row {row.key} seed {seed}", done, stage.epochs * stage.steps_per_epoch)
        return self._finish(row, seed, res.model.eval(), test_seqs, train_s,
                            {"frontend": fe_info["steps"], "row": done}, fe_info["wall_s"],
                            {"frontend": stage_dict(stage1), "row": stage_dict(stage)})

    def _vsvio_run(self, row: Row, seed: int) -> dict:
        from dbvio_train.model import ModelConfig

        train_seqs, test_seqs = self.data.get(row.depth)
        base = self.base.model_config()
        model = {"preset": self.base.model.get("preset", "small"), **ModelConfig.vsvio(base).to_dict()}
        # as many steps as a row's front-end and decoder stages together ran (to within one per epoch)
        per_pass = self.per_pass(row.depth)
        steps = sum(st.epochs * st.steps_per_epoch for st in self.fitted_stages(row.depth))
        stage = dataclasses.replace(spread(self.base.stages[0], steps, per_pass), name="vsvio", decoder="single")
        cfg = _train_config(self.base, model, (stage,), seed)
        self._log(f"row vsvio seed {seed}: {steps} steps end to end")
        t = time.perf_counter()
        res = _train(cfg, self.out / "rows" / row.key / f"seed{seed}", train_seqs, self.progress)
        train_s = time.perf_counter() - t
        done = steps_done(res)
        check_steps(f"row vsvio seed {seed}", done, stage.epochs * stage.steps_per_epoch)
        return self._finish(row, seed, res.model.eval(), test_seqs, train_s, {"frontend": 0, "row": done}, 0.0,
                            {"end_to_end": stage_dict(stage)})

    def _finish(self, row: Row, seed: int, model, test_seqs: list, train_s: float, steps: dict,
                frontend_s: float, stages: dict[str, dict]) -> dict:
        t = time.perf_counter()
        metrics, trajs = evaluate_model(model, test_seqs, self.data.plan.lengths_m)
        if seed == 0:
            self._save_trajectories(row.key, trajs)
        run = {"row": row.key, "seed": seed, "steps": steps, "stages": stages,
               "wall_s": train_s + time.perf_counter() - t,
               "frontend_wall_s": frontend_s, "sequences": metrics, "model_config": model.cfg.to_dict(),
               "commit": self.commit}
        _write_json(self.run_path(row.key, seed), run)
        return run

    # ------------------------------------------------------------------ classical rows
    def classical_run(self, row: Row) -> dict:
        """Tune a classical row on training sequences, run it once on the held-out ones (or read it
        back / record why it was skipped)."""
        if (done := self.done(row.key, None)) is not None:
            return done
        from dbvio_train.peers.inputs import peer_inputs_from_sequence

        train_seqs, test_seqs = self.data.get(row.depth)

        def skipped(reason: str) -> dict:
            run = {"row": row.key, "skipped": reason, "commit": self.commit}
            _write_json(self.run_path(row.key, None), run)
            self._log(f"row {row.key}: skipped ({reason})")
            return run

        try:
            peer = ClassicalPeer(row)
            t = time.perf_counter()
            self._log(f"row {row.key}: tuning on {TUNING_SEQUENCES} training sequences")
            tuning = peer.tune(train_seqs, self.data.plan.lengths_m, self._visual_params(row))
            tune_s = time.perf_counter() - t
            self._log(f"row {row.key}: {len(test_seqs)} held-out sequences")
            metrics, trajs, diag = {}, {}, {}
            for seq in test_seqs:
                T, d = peer.run(peer_inputs_from_sequence(seq, depth=peer.depth_mode))
                metrics[seq.name] = score(seq.T_world_cam, T, self.data.plan.lengths_m)
                trajs[seq.name], diag[seq.name] = T, d
        except PeerSkipped as e:
            return skipped(e.reason)
        self._save_trajectories(row.key, trajs)
        run = {"row": row.key, "seed": None, "steps": {}, "wall_s": time.perf_counter() - t, "tuning_wall_s": tune_s,
               "params": peer.params, "tuning": tuning, "sequences": metrics, "diagnostics": diag,
               "commit": self.commit}
        _write_json(self.run_path(row.key, None), run)
        return run

    def _visual_params(self, row: Row) -> dict | None:
        """``gtsam_vio``'s start: the tuned parameters of its visual front-end's own row, when it ran."""
        if row.peer != "gtsam_vio":
            return None
        from dbvio_train.peers.registry import make_params

        front = make_params("gtsam_vio").visual_peer
        done = self.done(front, None)
        return {"visual_params": done["params"]} if done and "params" in done else None


#: training sequences (evenly picked) a classical peer is tuned on
TUNING_SEQUENCES = 3


class PeerSkipped(Exception):
    """A classical peer that cannot run here (its extra or its module is missing); ``reason`` says which."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class ClassicalPeer:
    """A row's peer through the peers' registry (:mod:`dbvio_train.peers.registry`): tuned on training
    sequences only (:func:`dbvio_train.peers.tuning.tune_peer`, a coordinate search of its documented
    parameters), then run with the tuned parameters.

    Raises :class:`PeerSkipped` when the peers package does not import here or the peer's optional
    dependency (the ``study`` extra) does not.
    """

    def __init__(self, row: Row):
        try:
            from dbvio_train.peers.base import PeerUnavailableError
            from dbvio_train.peers.registry import peer_available, peer_spec
        except ImportError as e:
            raise PeerSkipped(f"dbvio_train.peers does not import here ({type(e).__name__}: {e})") from None
        self.name, self._unavailable = row.peer, PeerUnavailableError
        try:
            self.spec = peer_spec(row.peer)
            peer_available(row.peer)
        except PeerUnavailableError as e:
            raise PeerSkipped(e.reason) from None
        self.depth_mode = "sequence" if self.spec.needs_depth else "none"
        self.params: dict[str, Any] | None = None

    def tune(self, train_seqs: list, lengths_m: tuple[float, ...], base: dict | None) -> dict[str, Any]:
        """Tune on :data:`TUNING_SEQUENCES` evenly picked training sequences; returns what was done."""
        from dbvio_train.peers.tuning import training_cases, tune_peer

        cases, lengths = training_cases(train_seqs, lengths_m, TUNING_SEQUENCES, self.depth_mode)
        try:
            res = tune_peer(self.name, cases, lengths, base=base)
        except self._unavailable as e:
            raise PeerSkipped(e.reason) from None
        self.params = res.best_params
        return {"cases": list(res.cases), "lengths_m": list(lengths), "objective_t_rel_pct": res.best_objective,
                "trials": len(res.trials), "base": base}

    def run(self, inputs) -> tuple[np.ndarray, dict]:
        from dbvio_train.peers.registry import run_peer

        try:
            res = run_peer(self.name, inputs, self.params)
        except self._unavailable as e:  # a dependency imported lazily inside the peer
            raise PeerSkipped(e.reason) from None
        return res.T_world_cam, _jsonable(res.diagnostics)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, np.ndarray):
            v = v.tolist() if v.size <= 16 else {"mean": float(np.mean(v)), "size": int(v.size)}
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            v = v.item()
        out[k] = v
    return out


def run_study(preset: StudyPreset, out: str | Path, seeds: int = 3, rows: list[str] | None = None,
              budget: Budget | None = None, progress: bool = True, argv: list[str] | None = None,
              report_only: bool = False) -> dict:
    """Run (or resume) the study into ``out``; returns the content of ``study.json``.

    ``report_only``: train and run nothing; report every chosen row with the runs it has finished
    (a learned row over the seeds ``< seeds`` that are done, so a study run in parts gets one table
    of all its rows; the ``runs`` column says how many each has), leaving out rows with none.
    """
    import torch

    from .presets import BUDGETS
    from .report import write_report
    from .rows import rows_for

    if seeds < 1:
        raise StudyError(f"seeds must be >= 1, got {seeds}")
    budget = budget or BUDGETS["study"]
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    t0 = time.perf_counter()
    runner = StudyRunner(preset, out, budget, progress)
    chosen = rows_for(preset.rows, rows)
    if report_only:
        runs = _finished_runs(runner, chosen, seeds)
        return write_report(runner, [r for r in chosen if r.key in runs], runs, seeds, time.perf_counter() - t0,
                            argv or [])
    runs: dict[str, list[dict]] = {}
    # one depth source at a time (its frames in memory), seeds inside it; aliases take their source's runs
    for depth in ("rendered", "mono", "stereo"):
        group = [r for r in chosen if r.depth == depth and r.same_as is None]
        for row in (r for r in group if r.kind in ("learned", "vsvio")):
            for seed in range(seeds):
                runs.setdefault(row.key, []).append(runner.learned_run(row, seed))
        for row in (r for r in group if r.kind == "peer"):
            runs[row.key] = [runner.classical_run(row)]
    for row in (r for r in chosen if r.same_as is not None):
        runs[row.key] = runs.get(row.same_as) or [runner.learned_run(dataclasses.replace(
            row, key=row.same_as, same_as=None), s) for s in range(seeds)]
    return write_report(runner, chosen, runs, seeds, time.perf_counter() - t0, argv or [])


def _finished_runs(runner: StudyRunner, chosen: list[Row], seeds: int) -> dict[str, list[dict]]:
    """``{row key: its finished runs}`` read from the folder (aliases take their source's)."""
    runs: dict[str, list[dict]] = {}
    for row in chosen:
        key = row.same_as or row.key
        if row.kind == "peer":
            found = [d for d in (runner.done(key, None),) if d is not None]
        else:
            found = [d for s in range(seeds) if (d := runner.done(key, s)) is not None]
        if found:
            runs[row.key] = found
    return runs
