"""The trainer on a tiny synthetic set: stages, exact resume, bf16, metrics, dbvio-eval.

Tiny = 2 synthetic car sequences of 1.5 s at 32x64, width_mult 0.125, 2-4 steps.
"""

import csv
import json

import numpy as np
import pytest
import torch

from dbvio_runtime.trajectory_io import read_kitti, read_tum
from dbvio_train.train.checkpoint import load_checkpoint, load_checkpoint_dict
from dbvio_train.train.config import TrainConfig
from dbvio_train.train.evaluate import main as eval_main
from dbvio_train.train.evaluate import predict_relative_poses, predict_sequence
from dbvio_train.train.loop import train
from dbvio_train.train.sources import build_sequences


def tiny_raw(**top):
    raw = {
        "data": {"kind": "synthetic", "synthetic_seconds": 1.5, "synthetic_height": 32, "synthetic_width": 64,
                 "synthetic_num_train": 2, "synthetic_num_test": 1, "stride": 2, "augment": True},
        "model": {"preset": "small", "height": 32, "width": 64, "width_mult": 0.125, "hidden_size": 32,
                  "visual_dim": 64, "imu_dim": 32, "lstm_layers": 1},
        "batch_size": 2, "seq_len": 4, "seed": 3, "checkpoint_every_steps": 1,
        "stages": [
            {"name": "frontend", "decoder": "single", "epochs": 1, "steps_per_epoch": 2,
             "lr_schedule": [[0, 1e-3]]},
            {"name": "dual_age", "decoder": "dual", "freeze_frontend": True, "epochs": 2, "steps_per_epoch": 1,
             "lr_schedule": [[0, 1e-3], [1, 1e-4]], "lambda1": 0.2, "lambda2": 16.0},
        ],
    }
    raw.update(top)
    return raw


@pytest.fixture(scope="module")
def cfg():
    return TrainConfig.from_dict(tiny_raw())


@pytest.fixture(scope="module")
def sequences(cfg):
    return build_sequences(cfg.data, "train")


@pytest.fixture(scope="module")
def straight(cfg, sequences, tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    return out, train(cfg, out, sequences, progress=False)


def test_stages_run_and_log(straight, cfg, sequences):
    out, result = straight
    assert result.finished and result.checkpoint_path.name == "final.pt"
    assert [r["step"] for r in result.history] == [1, 2, 3, 4]
    assert [r["stage"] for r in result.history] == ["frontend", "frontend", "dual_age", "dual_age"]
    assert [r["lr"] for r in result.history] == [1e-3, 1e-3, 1e-3, 1e-4]  # the rate each step used
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {"stage", "epoch", "step", "loss", "loss_pose", "loss_acc_t", "loss_acc_r", "lr"} <= set(rows[0])
    assert [float(r["loss"]) for r in rows] == pytest.approx([r["loss"] for r in result.history])
    assert all(np.isfinite(r["loss"]) for r in result.history)
    ckpt = load_checkpoint_dict(result.checkpoint_path)
    assert {"model", "model_config", "train_config", "optimizer", "scheduler", "rng", "stage", "epoch", "step",
            "meta"} <= set(ckpt)
    assert ckpt["step"] == 4 and ckpt["meta"]["dataset"] == "synthetic"
    # the rig travels with the checkpoint, so the export's manifest gets the real R_bc for AGE
    np.testing.assert_allclose(ckpt["meta"]["T_body_cam"], sequences[0].T_bc, atol=1e-12)
    assert not np.allclose(ckpt["meta"]["T_body_cam"], np.eye(4))
    assert ckpt["meta"]["imu_rate_hz"] == pytest.approx(100.0, rel=1e-6)
    assert TrainConfig.from_dict(ckpt["train_config"]) == cfg


def test_frozen_frontend_keeps_its_weights_and_the_dual_branches_learn(straight):
    out, result = straight
    after_stage1, _ = load_checkpoint(out / "checkpoints" / "stage_frontend.pt")
    final, _ = load_checkpoint(result.checkpoint_path)
    s1, s2 = after_stage1.state_dict(), final.state_dict()
    frontend = {n for n, _ in final.named_parameters() if n.split(".")[0] in
                ("rgb_encoder", "depth_encoder", "visual_fusion", "inertial_raw")}
    assert frontend
    for name in frontend:
        assert torch.equal(s1[name], s2[name]), name
    # batch-norm running statistics of the frozen front-end are frozen too
    for name in s1:
        if "running_mean" in name and name.split(".")[0] in ("rgb_encoder", "depth_encoder"):
            assert torch.equal(s1[name], s2[name]), name
    changed = [n for n in s2 if n.startswith(("branch_rot", "branch_trans")) and not torch.equal(s1[n], s2[n])]
    assert changed


def test_resume_gives_the_same_loss_curve(cfg, sequences, straight, tmp_path):
    _, ref = straight
    first = train(cfg, tmp_path, sequences, progress=False, stop_after_steps=2)
    assert not first.finished and [r["step"] for r in first.history] == [1, 2]
    second = train(cfg, tmp_path, sequences, progress=False, resume=True)
    assert second.finished
    assert [r["step"] for r in second.history] == [1, 2, 3, 4]
    np.testing.assert_allclose([r["loss"] for r in second.history], [r["loss"] for r in ref.history],
                               rtol=1e-6, atol=0)
    a, b = load_checkpoint_dict(second.checkpoint_path), load_checkpoint_dict(ref.checkpoint_path)
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-6, atol=1e-7)


def test_resume_mid_epoch_with_workers(sequences, tmp_path):
    """Stop inside an epoch of a 2-worker loader with augmentation: the curve still matches."""
    raw = tiny_raw(num_workers=2, checkpoint_every_steps=0)
    raw["stages"] = [dict(raw["stages"][0], steps_per_epoch=3)]
    cfg = TrainConfig.from_dict(raw)
    ref = train(cfg, tmp_path / "ref", sequences, progress=False)
    train(cfg, tmp_path / "cut", sequences, progress=False, stop_after_steps=1)
    again = train(cfg, tmp_path / "cut", sequences, progress=False, resume=True)
    np.testing.assert_allclose([r["loss"] for r in again.history], [r["loss"] for r in ref.history], rtol=1e-6)


def test_bf16_autocast_trains(sequences, tmp_path):
    raw = tiny_raw(amp="bf16")
    raw["stages"] = raw["stages"][:1]
    res = train(TrainConfig.from_dict(raw), tmp_path, sequences, progress=False)
    assert len(res.history) == 2 and all(np.isfinite(r["loss"]) for r in res.history)
    # the run's metadata says what precision each stage really trained in
    meta = load_checkpoint_dict(res.checkpoint_path)["meta"]
    assert meta["precision"] == {raw["stages"][0]["name"]: {"amp": "bf16", "bf16": True, "dtype": "bf16",
                                                            "grad_scaler": False}}


def test_predict_sequence_carries_state_and_is_window_independent(straight, sequences):
    _, result = straight
    model, _ = load_checkpoint(result.checkpoint_path)
    seq = sequences[0]
    T = predict_sequence(model, seq)
    assert T.shape == (len(seq), 4, 4)
    np.testing.assert_array_equal(T[0], seq.T_world_cam[0])
    pairwise = predict_relative_poses(model, seq, window=1)
    np.testing.assert_allclose(predict_relative_poses(model, seq, window=4), pairwise, rtol=1e-5, atol=1e-6)
    # resetting the state every 3 pairs gives different poses: the state really is carried
    reset = np.concatenate([
        predict_relative_poses(model, _Slice(seq, a, min(a + 3, len(seq) - 1)), window=3)
        for a in range(0, len(seq) - 1, 3)])
    assert reset.shape == pairwise.shape
    assert not np.allclose(reset[3:], pairwise[3:], atol=1e-6)
    # carry_state=False is that reset: every window of 3 pairs from a zero state
    np.testing.assert_allclose(predict_relative_poses(model, seq, window=3, carry_state=False), reset,
                               rtol=1e-5, atol=1e-6)


class _Slice:
    """Frames a..b of a sequence with AGE phi taken from the whole run (only the LSTM state resets)."""

    def __init__(self, seq, a, b):
        self.s, self.a, self.b = seq, a, b
        self.name, self.has_depth = seq.name, seq.has_depth
        self.T_world_cam = seq.T_world_cam[a:b + 1]

    def __len__(self):
        return self.b - self.a + 1

    def load_rgb(self, i):
        return self.s.load_rgb(self.a + i)

    def load_depth(self, i):
        return self.s.load_depth(self.a + i)

    def imu_windows(self, k):
        return self.s.imu_windows(k)[self.a:self.b]

    def age_phi(self, k):
        return self.s.age_phi(k)[self.a:self.b]

    def relative_pose_labels(self):
        return self.s.relative_pose_labels()[self.a:self.b]


def test_dbvio_eval_writes_trajectories_metrics_and_table(straight, tmp_path):
    _, result = straight
    out = tmp_path / "eval"
    assert eval_main(["--checkpoint", str(result.checkpoint_path), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    (name, m), = metrics["sequences"].items()
    assert np.isfinite(m["ate_rmse_m"]) and m["ate_alignment"] == "none"
    kitti = read_kitti(out / f"{name}_est.kitti.txt")
    tum = read_tum(out / f"{name}_est.tum.txt")
    assert kitti.T_world_cam.shape == tum.T_world_cam.shape == (m["num_frames"], 4, 4)
    np.testing.assert_allclose(kitti.T_world_cam, tum.T_world_cam, atol=1e-6)
    assert "t_rel (%)" in (out / "results.md").read_text()
    assert (out / f"{name}_top_view.png").stat().st_size > 0


def test_stage_train_parts_select_parameters(cfg):
    from dbvio_train.model import DBVIO
    from dbvio_train.train.config import StageConfig
    from dbvio_train.train.stages import StageError, apply_stage

    model = DBVIO(cfg.model_config())
    only = apply_stage(model, StageConfig(name="s", decoder="dual", train=("branch_rot",)))
    assert {id(p) for p in only} == {id(p) for p in model.branch_rot.parameters()}
    dual = apply_stage(model, StageConfig(name="s", decoder="dual", freeze_frontend=True))
    ids = {id(p) for p in dual}
    assert ids == {id(p) for p in model.decoder_parameters("dual")}  # AGE encoder + both branches
    assert not ids & {id(p) for p in model.branch_single.parameters()}
    assert all(not p.requires_grad for p in model.frontend_parameters())
    with pytest.raises(StageError, match="unknown train part"):
        apply_stage(model, StageConfig(name="s", train=("lstm",)))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error raised without CUDA")
def test_cuda_device_without_cuda_is_a_clear_error(sequences, tmp_path):
    from dbvio_train.train.loop import TrainingError

    with pytest.raises(TrainingError, match="no CUDA device"):
        train(TrainConfig.from_dict(tiny_raw(device="cuda")), tmp_path, sequences, progress=False)


def test_budget_scales_every_stage_to_fit_and_keeps_the_schedule_shape(cfg):
    from dbvio_train.train.budget import MIN_STEPS_PER_EPOCH, scale_stages, step_scale

    sps = {"frontend": 0.5, "dual_age": 0.1}
    steps = {"frontend": 1000, "dual_age": 500}  # 550 s predicted
    assert step_scale(sps, steps, 600.0) == 1.0
    assert step_scale(sps, steps, 275.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no time left"):
        step_scale(sps, steps, -5.0)
    big = TrainConfig.from_dict(tiny_raw(stages=[
        {"name": "frontend", "decoder": "single", "epochs": 4, "steps_per_epoch": 200, "lr_schedule": [[0, 1e-3], [3, 1e-4]]},
        {"name": "dual_age", "decoder": "dual", "freeze_frontend": True, "epochs": 2, "steps_per_epoch": 30,
         "lr_schedule": [[0, 1e-3]]}]))
    small = scale_stages(big, 0.25)
    assert [s.steps_per_epoch for s in small.stages] == [50, MIN_STEPS_PER_EPOCH]
    assert [(s.epochs, s.lr_schedule) for s in small.stages] == [(s.epochs, s.lr_schedule) for s in big.stages]
    assert scale_stages(big, 1.0) is big


def test_fit_to_budget_probes_each_stage_and_shortens_only_when_needed(cfg, sequences, monkeypatch):
    from dbvio_train.train.budget import fit_to_budget

    same, plan = fit_to_budget(cfg, sequences, budget_s=1e6, probe_steps=2)
    assert same == cfg and plan.step_scale == 1.0
    assert set(plan.seconds_per_step) == {"frontend", "dual_age"} and all(v > 0 for v in plan.seconds_per_step.values())
    assert plan.planned_steps == {"frontend": 2, "dual_age": 2}
    # a budget of a quarter of the predicted time shortens the stage (probe noise is far below 4x)
    big = TrainConfig.from_dict(tiny_raw(stages=[dict(tiny_raw()["stages"][0], steps_per_epoch=40)]))
    _, probe = fit_to_budget(big, sequences, budget_s=1e6, probe_steps=2)
    short, plan = fit_to_budget(big, sequences, budget_s=probe.predicted_s / 4, probe_steps=2)
    assert plan.step_scale < 1.0
    assert short.stages[0].steps_per_epoch < 40
    # stage 1 is planned with a margin: a budget of exactly the probe's prediction still shortens it,
    # to 1 / margin of its steps when it is the only stage
    fixed = {"frontend": 0.5}
    monkeypatch.setattr("dbvio_train.train.budget.probe_seconds_per_step", lambda *a, **k: fixed)
    _, plan = fit_to_budget(big, sequences, budget_s=0.5 * 40, probe_steps=2, first_stage_margin=1.25)
    assert plan.first_stage_margin == 1.25 and plan.step_scale == pytest.approx(0.8)
    assert plan.predicted_s == pytest.approx(20.0)  # the prediction stays the probe's own
    with pytest.raises(ValueError, match="first_stage_margin"):
        fit_to_budget(big, sequences, budget_s=20.0, first_stage_margin=0.9)


def test_budget_guard_refits_the_stages_left_once_to_the_time_left():
    """When the first stage has run, the stages left get the time that is left, by one factor on their configured
    steps, at the probe's rates (times the first stage's slowdown against its probe, never a speed-up); later
    boundaries keep that, so alternative later stages keep equal steps."""
    from dbvio_train.train.budget import MIN_STEPS_PER_EPOCH, BudgetGuard, BudgetPlan, scale_stages

    configured = TrainConfig.from_dict(tiny_raw(stages=[
        {"name": "frontend", "decoder": "single", "epochs": 4, "steps_per_epoch": 200, "lr_schedule": [[0, 1e-3]]},
        {"name": "dual_age", "decoder": "dual", "freeze_frontend": True, "epochs": 2, "steps_per_epoch": 100,
         "lr_schedule": [[0, 1e-3]]},
        {"name": "no_db", "decoder": "single", "freeze_frontend": True, "epochs": 2, "steps_per_epoch": 100,
         "lr_schedule": [[0, 1e-3]]}]))
    plan = BudgetPlan(budget_s=250.0, seconds_per_step={"frontend": 0.5, "dual_age": 0.1, "no_db": 0.1},
                      planned_steps={"frontend": 800, "dual_age": 200, "no_db": 200}, predicted_s=440.0,
                      step_scale=0.5)
    planned = scale_stages(configured, 0.5)  # 4 x 100, 2 x 50, 2 x 50 steps: 200 + 10 + 10 s predicted
    now = [0.0]

    def guard_at(t):
        now[0] = t
        g = BudgetGuard(configured, plan, started=0.0, clock=lambda: now[0])
        return g, g(1, planned)

    # the first stage ran faster than its probe (0.75x): the later ones get all their steps back (40 s at the
    # probe's rates, 100 s left), not a speed-up on top
    g, fast = guard_at(150.0)
    assert [s.steps_per_epoch for s in fast.stages] == [100, 100, 100]
    assert fast.stages[0] == planned.stages[0] and fast.stages[1:] == configured.stages[1:]
    assert g.to_dict()[0] == {"stage": "dual_age", "elapsed_s": 150.0, "left_s": 100.0, "speed": pytest.approx(0.75),
                              "predicted_s": pytest.approx(40.0), "step_scale": 1.0}
    now[0] = 249.0  # a later boundary keeps the re-fit: both decoders run the same steps
    assert g(2, fast) is fast and len(g.to_dict()) == 1
    # 1.2x slower: 40 s would take 48 s, 10 s are left -> one factor for both later stages
    g, slow = guard_at(240.0)
    assert slow.stages[1].steps_per_epoch == slow.stages[2].steps_per_epoch == round(100 * 10.0 / 48.0)
    assert [(s.epochs, s.lr_schedule) for s in slow.stages] == [(s.epochs, s.lr_schedule) for s in configured.stages]
    assert g.to_dict()[0]["step_scale"] == pytest.approx(10.0 / 48.0)
    # over budget already: the fewest steps an epoch may have
    g, late = guard_at(300.0)
    assert late.stages[1].steps_per_epoch == late.stages[2].steps_per_epoch == MIN_STEPS_PER_EPOCH
    assert g.to_dict()[0]["step_scale"] == 0.0


def test_budget_guard_ends_stage_one_early_when_another_epoch_would_eat_the_later_stages_time():
    from dbvio_train.train.budget import BudgetGuard, BudgetPlan

    planned = TrainConfig.from_dict(tiny_raw(stages=[
        {"name": "frontend", "decoder": "single", "epochs": 4, "steps_per_epoch": 100, "lr_schedule": [[0, 1e-3]]},
        {"name": "dual_age", "decoder": "dual", "freeze_frontend": True, "epochs": 2, "steps_per_epoch": 50,
         "lr_schedule": [[0, 1e-3]]}]))
    plan = BudgetPlan(budget_s=250.0, seconds_per_step={"frontend": 0.5, "dual_age": 0.2},
                      planned_steps={"frontend": 400, "dual_age": 100}, predicted_s=220.0, step_scale=1.0)
    now = [0.0]
    guard = BudgetGuard(planned, plan, started=0.0, clock=lambda: now[0], planned=planned)
    now[0] = 60.0  # one epoch in 60 s: 190 s left, another epoch still leaves the 20 s the later stage needs
    assert guard.end_stage_early(0, 0) is False
    now[0] = 200.0  # three epochs at 66.7 s each: 50 s left, another epoch would leave none
    assert guard.end_stage_early(0, 2) is True
    assert guard.end_stage_early(1, 0) is False  # only stage 1 is ever ended
    (cut,) = guard.cuts
    assert cut["stage"] == "frontend" and cut["after_epoch"] == 2 and cut["epochs"] == 4
    assert cut["left_s"] == pytest.approx(50.0) and cut["later_stages_planned_s"] == pytest.approx(20.0)
    assert BudgetGuard(planned, plan, started=0.0, clock=lambda: 1e9).end_stage_early(0, 0) is False  # no plan given


def test_end_stage_early_starts_the_next_stage_and_a_resume_goes_there(cfg, sequences, tmp_path):
    raw = tiny_raw()
    raw["stages"][0] = dict(raw["stages"][0], epochs=3, steps_per_epoch=1)
    two = TrainConfig.from_dict(raw)
    calls = []

    def end(index, epoch):
        calls.append((index, epoch))
        return index == 0

    res = train(two, tmp_path / "a", sequences, progress=False, end_stage_early=end)
    assert calls == [(0, 0), (1, 0)]  # after every epoch but a stage's last
    assert [r["stage"] for r in res.history] == ["frontend", "dual_age", "dual_age"] and res.finished
    assert (tmp_path / "a" / "checkpoints" / "stage_frontend.pt").is_file()
    ckpt = load_checkpoint_dict(tmp_path / "a" / "checkpoints" / "stage_frontend.pt")
    assert (ckpt["stage"], ckpt["epoch"], ckpt["batch"], ckpt["step"]) == (1, 0, 0, 1)  # a resume starts stage 2


def test_before_stage_changes_the_later_stages_steps_and_nothing_else(cfg, sequences, tmp_path):
    import dataclasses

    from dbvio_train.errors import ConfigError

    calls = []

    def longer(index, c):
        calls.append((index, c))
        return dataclasses.replace(c, stages=c.stages[:index] + (dataclasses.replace(c.stages[index], steps_per_epoch=2),))

    res = train(cfg, tmp_path / "a", sequences, progress=False, before_stage=longer)
    assert [i for i, _ in calls] == [1] and calls[0][1] == cfg  # once, before the second stage
    assert [r["stage"] for r in res.history] == ["frontend"] * 2 + ["dual_age"] * 4
    assert res.config.stages[1].steps_per_epoch == 2 and res.config.stages[0] == cfg.stages[0]
    assert TrainConfig.from_dict(load_checkpoint_dict(res.checkpoint_path)["train_config"]) == res.config

    def other_lr(index, c):
        return dataclasses.replace(c, stages=c.stages[:index] + (dataclasses.replace(c.stages[index], alpha=1.0),))

    with pytest.raises(ConfigError, match="more than steps_per_epoch of stage 'dual_age'"):
        train(cfg, tmp_path / "b", sequences, progress=False, before_stage=other_lr)
    with pytest.raises(ConfigError, match="outside the stages"):
        train(cfg, tmp_path / "c", sequences, progress=False,
              before_stage=lambda i, c: dataclasses.replace(c, grad_clip_norm=1.0))


@pytest.mark.slow
def test_age_init_from_raw_starts_the_stage_at_the_raw_encoder_once_and_resumes_exactly(sequences, tmp_path):
    """``age_init = "from_raw"``: at its start the AGE stage copies the trained raw inertial encoder into the
    AGE encoder (attitude inputs at zero weight); a resume inside the stage keeps its own weights (the same
    curve as a straight run), one that starts at the stage boundary applies it there."""
    raw = tiny_raw()
    raw["stages"][1]["age_init"] = "from_raw"
    cfg = TrainConfig.from_dict(raw)
    ref = train(cfg, tmp_path / "ref", sequences, progress=False)
    model, _ = load_checkpoint(ref.checkpoint_path)
    age, raw_enc = model.inertial_age.conv[0].weight.detach(), model.inertial_raw.conv[0].weight.detach()
    # two Adam steps at lr <= 1e-3 move each weight by about 1.1e-3 at most from where the stage put it
    assert (age[:, :6] - raw_enc).abs().max() < 2.5e-3 and age[:, 6:].abs().max() < 2.5e-3
    fresh, _ = load_checkpoint(tmp_path / "ref" / "checkpoints" / "stage_frontend.pt")  # stage 1 leaves AGE alone
    assert (fresh.inertial_age.conv[0].weight.detach()[:, :6] - raw_enc).abs().max() > 1e-2
    for stop in (2, 3):  # at the stage boundary; inside the AGE stage
        cut = tmp_path / f"cut{stop}"
        train(cfg, cut, sequences, progress=False, stop_after_steps=stop)
        again = train(cfg, cut, sequences, progress=False, resume=True)
        np.testing.assert_allclose([r["loss"] for r in again.history], [r["loss"] for r in ref.history],
                                   rtol=1e-6, atol=0)
