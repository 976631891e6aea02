"""dbvio-study end to end on the tiny preset: 2 learned rows x 2 seeds sharing one front-end, dead
reckoning, the json schema, the tables, resume (finished rows are read back, nothing retrains) and
the equal-budget guard.  Tiny = the CI demo plan without replay (3 s training, 6 s held-out), 2 steps."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dbvio_train.study import BUDGETS, StudyError, get_preset, parse_budget, run_study
from dbvio_train.study.cli import main as study_main
from dbvio_train.study.presets import spread
from dbvio_train.study.rows import ROWS, rows_for
from dbvio_train.train.checkpoint import load_checkpoint_dict

METRICS = ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    torch.set_num_threads(1)
    rows = ["dgf", "full", "full_age_warm", "full_age_warm_no_phi", "rgbd_pnp", "imu_dead_reckoning"]
    doc = run_study(get_preset("tiny"), out, seeds=2, rows=rows,
                    budget=BUDGETS["tiny"], progress=False)
    return out, doc


def test_study_json_schema_and_tables(study):
    out, doc = study
    assert json.loads((out / "study.json").read_text()) == json.loads(json.dumps(doc))
    assert doc["preset"] == "tiny" and doc["seeds"] == 2 and doc["commit"]
    assert list(doc["rows"]) == ["dgf", "full", "full_age_warm", "full_age_warm_no_phi", "rgbd_pnp",
                                 "imu_dead_reckoning"]
    for key in ("dgf", "full", "full_age_warm"):
        row = doc["rows"][key]
        for m in METRICS:
            s = row[m]
            assert set(s) == {"mean", "std", "runs"} and len(s["runs"]) == 2
            assert s["mean"] == pytest.approx(np.mean(s["runs"])) and s["std"] == pytest.approx(np.std(s["runs"], ddof=1))
        assert row["steps"] == 4 and row["steps_per_stage"] == {"frontend": 2, "row": 2} and row["wall_s"] > 0
        assert row["t_rel_pct"]["runs"][0] != row["t_rel_pct"]["runs"][1]  # the seeds differ
        assert {k: st["epochs"] * st["steps_per_epoch"] for k, st in row["stages"].items()} == row["steps_per_stage"]
    # the report's stages are the ones that ran (epochs fitted to the data), not the config's plan
    assert doc["stages_as"] == "ran" and doc["stages"] == doc["rows"]["dgf"]["stages"]
    pnp = json.loads((out / "rows" / "rgbd_pnp" / "run.json").read_text())  # tuned on training data only
    assert pnp["tuning"]["cases"] and all(c.startswith("train_") for c in pnp["tuning"]["cases"])
    assert pnp["tuning"]["trials"] > 1 and pnp["params"]["detector"] in ("gftt", "orb")
    assert len(doc["rows"]["rgbd_pnp"]["t_rel_pct"]["runs"]) == 1
    dr = doc["rows"]["imu_dead_reckoning"]
    assert len(dr["t_rel_pct"]["runs"]) == 1 and dr["t_rel_pct"]["std"] == 0.0
    md = (out / "study.md").read_text()
    assert "| ✗ | ✓ | ✗ |" in md and "| ✓ | ✓ | ✓ |" in md and "ATE SE(3) (m)" in md and " ± " in md
    assert (out / "plots" / "rows_t_rel_r_rel.png").stat().st_size > 5000
    # the frame-to-frame rotation diagnostic: seed 0's trajectories against the held-out ground truth
    rot = doc["rotation_per_step"]
    gt = dict(np.load(out / "held_out_ground_truth.npz"))
    est = dict(np.load(out / "rows" / "full" / "trajectories.npz"))
    from dbvio_train.eval.ate_rpe import relative_pose_error

    errs = np.concatenate([relative_pose_error(T, est[n], delta=1).rot_errors_deg for n, T in gt.items()])
    assert rot["rows"]["full"]["median_deg"] == pytest.approx(np.median(errs))
    assert rot["rows"]["full"]["steps"] == rot["predict_no_rotation"]["steps"] == sum(len(T) - 1 for T in gt.values())
    steps_deg = np.concatenate([np.degrees(np.arccos(np.clip((np.trace(T[:-1, :3, :3].transpose(0, 2, 1) @ T[1:, :3, :3],
                                                                        axis1=1, axis2=2) - 1) / 2, -1, 1)))
                                for T in gt.values()])
    assert rot["predict_no_rotation"]["median_deg"] == pytest.approx(np.median(steps_deg), abs=1e-6)
    # the translation diagnostic: step lengths of seed 0 against the true ones
    tr = doc["translation_per_step"]
    true_steps = np.concatenate([np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) for T in gt.values()])
    est_steps = np.concatenate([np.linalg.norm(np.diff(est[n][:, :3, 3], axis=0), axis=1) for n in gt])
    full = tr["rows"]["full"]
    assert tr["predict_no_translation"]["median_error_m"] == pytest.approx(np.median(true_steps))
    assert full["path_ratio"] == pytest.approx(est_steps.sum() / true_steps.sum())
    assert full["speed_correlation"] == pytest.approx(np.corrcoef(est_steps, true_steps)[0, 1])
    errs_t = np.concatenate([relative_pose_error(T, est[n], delta=1).trans_errors_m for n, T in gt.items()])
    assert full["median_error_m"] == pytest.approx(np.median(errs_t))
    assert "## Per step (seed 0)" in md and "predicting no rotation / no translation (reference)" in md
    # standing still: the held-out times are kept beside the ground truth; the tiny drives never stop
    times = dict(np.load(out / "held_out_times.npz"))
    assert set(times) == set(gt) and all(len(times[n]) == len(T) for n, T in gt.items())
    assert doc["standing_still"]["segments"] is None and "## Standing still" not in md
    assert {"dgf", "full", "imu_dead_reckoning"} <= set(doc["standing_still"]["rows"])
    assert f"| {full['median_error_m']:.4f} | {full['path_ratio']:.3f} | {full['speed_correlation']:.3f} |" in md


def test_rows_share_one_frontend_per_seed_and_keep_it_frozen(study):
    out, _ = study
    assert sorted(p.name for p in (out / "frontends").iterdir()) == ["dgf_rendered"]
    for seed in (0, 1):
        fe = out / "frontends" / "dgf_rendered" / f"seed{seed}" / "checkpoints" / "final.pt"
        fe_ckpt = load_checkpoint_dict(fe)
        fe_model = fe_ckpt["model"]
        info = json.loads((fe.parents[1] / "frontend.json").read_text())
        assert info["steps"] == fe_ckpt["step"] == 2
        for key in ("dgf", "full"):
            ck = load_checkpoint_dict(out / "rows" / key / f"seed{seed}" / "checkpoints" / "final.pt")
            assert ck["meta"]["init_frontend"]["path"] == str(fe)
            for k, v in ck["model"].items():
                if k.startswith(("rgb_encoder.", "depth_encoder.", "visual_fusion.")):
                    assert torch.equal(v, fe_model[k]), (key, k)
        # the warm-started AGE row: its AGE encoder began as the front-end's raw encoder, attitude inputs at zero
        warm = load_checkpoint_dict(out / "rows" / "full_age_warm" / f"seed{seed}" / "checkpoints" / "final.pt")
        cold = load_checkpoint_dict(out / "rows" / "full" / f"seed{seed}" / "checkpoints" / "final.pt")
        assert [st["age_init"] for st in warm["train_config"]["stages"]] == ["from_raw"]
        assert [st["age_init"] for st in cold["train_config"]["stages"]] == ["keep"]
        w = "inertial_age.conv.0.weight"
        assert warm["model"][w][:, 6:].abs().max() < 1e-2 < cold["model"][w][:, 6:].abs().max()
        assert (warm["model"][w][:, :6] - fe_model["inertial_raw.conv.0.weight"]).abs().max() < 1e-2
        # trained with the attitude zeroed, its attitude weights got no gradient: still exactly zero
        no_phi = load_checkpoint_dict(out / "rows" / "full_age_warm_no_phi" / f"seed{seed}" / "checkpoints" / "final.pt")
        assert [(st["age_init"], st["use_age"]) for st in no_phi["train_config"]["stages"]] == [("from_raw", False)]
        assert torch.count_nonzero(no_phi["model"][w][:, 6:]) == 0


def test_resume_reads_finished_rows_back(study, monkeypatch):
    out, doc = study

    def no_training(*a, **k):
        raise AssertionError("a finished row was trained (or its data rendered) again")

    monkeypatch.setattr("dbvio_train.train.loop.train", no_training)
    monkeypatch.setattr("dbvio_train.demo.make_datasets", no_training)  # nor is any data rendered
    again = run_study(get_preset("tiny"), out, seeds=2, rows=["dgf", "full", "full_depth_gt", "rgbd_pnp",
                                                               "imu_dead_reckoning"],
                      budget=BUDGETS["tiny"], progress=False)
    for key in ("dgf", "full", "rgbd_pnp", "imu_dead_reckoning"):
        assert again["rows"][key]["t_rel_pct"] == doc["rows"][key]["t_rel_pct"]
    alias = again["rows"]["full_depth_gt"]
    assert alias["same_as"] == "full" and alias["ate_rmse_m"] == doc["rows"]["full"]["ate_rmse_m"]


def test_report_only_tables_what_is_finished_and_trains_nothing(study, monkeypatch, capsys):
    out, doc = study

    def no_training(*a, **k):
        raise AssertionError("--report-only trained or rendered something")

    monkeypatch.setattr("dbvio_train.train.loop.train", no_training)
    monkeypatch.setattr("dbvio_train.demo.make_datasets", no_training)
    # 3 seeds asked, 2 finished; `none` and `vsvio` never ran: left out, not trained
    assert study_main(["--preset", "tiny", "--out", str(out), "--seeds", "3", "--budget", "tiny", "--report-only",
                       "--rows", "none", "dgf", "full", "full_depth_gt", "vsvio", "imu_dead_reckoning",
                       "--quiet"]) == 0
    rep = json.loads((out / "study.json").read_text())
    assert list(rep["rows"]) == ["dgf", "full", "full_depth_gt", "imu_dead_reckoning"]
    assert rep["rows"]["full"]["t_rel_pct"] == doc["rows"]["full"]["t_rel_pct"]
    assert rep["rows"]["full"]["seeds"] == [0, 1] and rep["rows"]["full_depth_gt"]["same_as"] == "full"
    assert len(rep["rows"]["imu_dead_reckoning"]["t_rel_pct"]["runs"]) == 1
    assert "--report-only" in rep["command"] and "`none`" not in (out / "study.md").read_text()


def test_a_resumed_folder_must_keep_its_budget(study, capsys):
    out, _ = study
    with pytest.raises(StudyError, match="equal budgets"):
        run_study(get_preset("tiny"), out, seeds=1, rows=["dgf"], budget=parse_budget("3,2"), progress=False)
    assert study_main(["--preset", "tiny", "--out", str(out), "--rows", "dgf", "--budget", "3,2", "--quiet"]) == 2
    assert "equal budgets" in capsys.readouterr().err


def test_rows_and_budgets():
    assert [r.key for r in rows_for(get_preset("car").rows, ["full", "none"])] == ["none", "full"]
    with pytest.raises(Exception, match="not rows of this preset"):
        rows_for(get_preset("car").paper_table, ["db"])
    assert ROWS["none_prior"].model_overrides()["rotation_prior_without_age"] is True
    assert ROWS["full"].model_overrides()["age_rotation_prior"] is False  # the paper's network
    assert ROWS["full_depth_mono"].frontend == "dgf_mono" and ROWS["none"].frontend == "rgb"
    # the prior rows on deployment depth share the depth rows' front-ends; only the prior differs from them
    for src in ("mono", "stereo"):
        prior, plain = ROWS[f"full_prior_depth_{src}"], ROWS[f"full_depth_{src}"]
        assert prior.frontend == plain.frontend == f"dgf_{src}"
        assert {k: v for k, v in prior.model_overrides().items() if plain.model_overrides()[k] != v} == \
            {"age_rotation_prior": True}
    assert ROWS["vsvio"].frontend is None
    s1, s2 = get_preset("car").stages(BUDGETS["study"])
    assert s1.epochs * s1.steps_per_epoch >= 1200 and s2.epochs * s2.steps_per_epoch >= 600
    assert s1.freeze_frontend is False and s2.freeze_frontend is True
    short = spread(s1, 4)
    assert short.epochs == 4 and short.steps_per_epoch == 1 and short.lr_schedule[0][0] == 0
    with pytest.raises(Exception, match="--budget"):
        parse_budget("lots")


def test_the_mav_preset_is_the_demos_mav_plan():
    from dbvio_train.demo import PLANS

    mav = get_preset("mav")
    assert mav.plan() is PLANS[("mav", False)] and mav.config_name == PLANS[("mav", False)].config
    assert mav.paper_table == ("none", "db", "db_age", "age", "full")
    s1, s2 = mav.stages(BUDGETS["study"])
    # the MAV config's no-AGE / AGE stages become one decoder stage with the AGE input on
    assert s2.freeze_frontend and s2.use_age and s2.decoder == "dual"


def test_a_budget_the_data_cannot_hold_is_said_where_it_happens():
    """An epoch is at most one pass over the training windows, so a budget above that runs fewer steps:
    the row records what ran, and the runner warns (a car study asked for 1 800 decoder steps and ran 777)."""
    import warnings

    from dbvio_train.study.runner import check_steps

    with pytest.warns(RuntimeWarning, match="ran 777 of the budget's 1800 steps"):
        check_steps("row full seed 0", 777, 1800)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_steps("row full seed 0", 600, 600)


def test_a_budget_one_pass_cannot_hold_gets_more_epochs_with_the_schedule_stretched():
    """The car study asked for 1 800 decoder steps in the config's 3 epochs of at most 259 batches and
    ran 777: the stage now gets 7 epochs of 258 and its LR drop moves from epoch 2 of 3 to 5 of 7."""
    _, s2 = get_preset("car").stages(BUDGETS["study"])
    assert (s2.epochs, s2.lr_schedule) == (3, ((0, 1e-3), (2, 2e-4)))
    capped = spread(s2, 1800, max_steps_per_epoch=259)
    assert capped.epochs == 7 and capped.steps_per_epoch == 258 and capped.epochs * capped.steps_per_epoch >= 1800
    assert capped.lr_schedule == ((0, 1e-3), (5, 2e-4))
    assert spread(s2, 600, max_steps_per_epoch=259) == spread(s2, 600)  # fits: unchanged
    with pytest.raises(Exception, match="hold >= 1 batch"):
        spread(s2, 1800, max_steps_per_epoch=0)


def test_batches_per_pass_counts_the_windows_the_dataset_makes():
    from types import SimpleNamespace

    from dbvio_train.data.synthetic import make_sequence
    from dbvio_train.data.windows import VioWindowDataset
    from dbvio_train.study.runner import batches_per_pass

    seqs = [make_sequence("car", seconds=s, seed=i, height=16, width=32) for i, s in enumerate((2.0, 3.0))]
    cfg = SimpleNamespace(seq_len=4, batch_size=3, data=SimpleNamespace(stride=2))
    ds = VioWindowDataset(seqs, seq_len=4, stride=2, k=10, height=16, width=32, use_depth=False)
    assert batches_per_pass(cfg, seqs) == -(-len(ds) // 3)


def test_the_runner_counts_the_training_windows_once_per_depth_source(tmp_path, monkeypatch):
    """A learned row's front-end, its row stage and VS-VIO all fit their stages to the same windows:
    counted once per depth source, the stages are those of that count."""
    import dbvio_train.study.runner as runner_mod

    calls = []
    real = runner_mod.batches_per_pass
    monkeypatch.setattr(runner_mod, "batches_per_pass", lambda cfg, seqs: calls.append(len(seqs)) or real(cfg, seqs))
    r = runner_mod.StudyRunner(get_preset("tiny"), tmp_path, BUDGETS["tiny"], progress=False)
    first = r.fitted_stages("rendered")
    assert r.fitted_stages("rendered") == first and r.per_pass("rendered") == r.per_pass("rendered")
    assert len(calls) == 1
    assert first == get_preset("tiny").stages(BUDGETS["tiny"], real(r.base, r.data.get("rendered")[0]))


def test_standing_still_pools_each_rows_speed_on_the_static_segments():
    """A drive at 1 m/s that stops for 2 s: a row that keeps moving at 0.5 m/s there has median
    speed 0.5 m/s and accumulates 1 m; a row that stops reads 0; the table names both."""
    from dbvio_train.study.report import standing_still, standing_still_markdown

    t = np.arange(0, 6.0001, 0.1)
    x_gt = np.where(t < 2, t, np.where(t < 4, 2.0, 2.0 + (t - 4)))
    x_drift = np.where(t < 2, t, np.where(t < 4, 2.0 + 0.5 * (t - 2), 3.0 + (t - 4)))

    def traj(x):
        T = np.tile(np.eye(4), (len(x), 1, 1))
        T[:, 0, 3] = x
        return T

    gt = {"drive": traj(x_gt)}
    st = standing_still(gt, {"drive": t}, {"stops": {"drive": traj(x_gt)}, "drifts": {"drive": traj(x_drift)},
                                           "incomplete": {}})
    assert st["segments"]["num_segments"] == 1 and st["segments"]["static_s"] == pytest.approx(2.0)
    assert set(st["rows"]) == {"stops", "drifts"}  # a row without every held-out sequence is left out
    assert st["rows"]["stops"]["speed_median_m_s"] == pytest.approx(0.0, abs=1e-9)
    assert st["rows"]["drifts"]["speed_median_m_s"] == pytest.approx(0.5)
    assert st["rows"]["drifts"]["path_m"] == pytest.approx(1.0)
    md = "\n".join(standing_still_markdown({"standing_still": st, "rows": {"stops": {"label": "A"},
                                                                           "drifts": {"label": "B"}}}))
    assert "## Standing still (seed 0)" in md and "| B (`drifts`) | 0.500 | 0.500 | 1.00 |" in md
