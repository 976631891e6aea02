"""The main job, reduced: ``dbvio-demo --quick`` runs end to end and leaves every artefact."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path):
    from dbvio_runtime import Odometer
    from dbvio_train.demo import METHODS
    from dbvio_train.demo_cli import main

    out = tmp_path / "demo"
    assert main(["--out", str(out), "--quick", "--quiet", "--budget-s", "3600"]) == 0

    results = json.loads((out / "results.json").read_text())
    # the budget probe ran every stage and, with an hour to spare, left the configured steps alone
    budget = results["training_budget"]
    assert budget["step_scale"] == 1.0 and budget["budget_s"] > 3000
    assert set(budget["seconds_per_step"]) == set(results["steps_per_stage"]) == {"frontend", "dual_age", "no_db"}
    assert results["steps_per_stage"] == {"frontend": 3, "dual_age": 2, "no_db": 2}
    # the guard re-fitted the later stages once, after stage 1, and with the time left kept their steps
    assert [r["stage"] for r in budget["refits"]] == ["dual_age"] and budget["stage_cut"] == []
    assert all(r["step_scale"] == 1.0 and r["left_s"] > 3000 and r["speed"] > 0 for r in budget["refits"])
    assert "Before stage `dual_age`" in (out / "report.md").read_text()
    assert results["environment"]["physical_cores"] >= 1
    assert results["seed"] == 0  # what benchmarks.partial_view.recorded_plan redraws the sequences with
    for method in METHODS:
        for key in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m"):
            assert math.isfinite(results[method][key]), (method, key)
    report = (out / "report.md").read_text()
    assert "| DB-VIO (runtime, fp32) |" in report and "IMU dead reckoning" in report
    # issue 17: the car demo trains and runs on the depth a car rig has -- stereo, computed by dbvio-run
    # from each held-out folder's cam0/cam1 (no depth0 written), the OOD and standing-still sets too
    assert results["depth_source"] == "stereo" and results["plan"]["stereo_baseline_m"] == 0.54
    assert json.loads((out / "model" / "manifest.json").read_text())["meta"]["depth_source"] == {"source": "stereo"}
    for seq in (*results["held_out_sequences"], *results["ood"]["sequences"].values(),
                *results["static_check"]["sequences"]):
        mav = out / "data" / seq / "mav0"
        assert (mav / "cam1" / "data.csv").is_file() and not (mav / "depth0").exists(), seq
    for seq in results["held_out_sequences"]:
        assert (out / "data" / seq / "mav0" / "cam0" / "data.csv").is_file()
        for method in METHODS + ("ground_truth",):
            assert (out / "trajectories" / method / f"{seq}.tum.txt").is_file()
            assert (out / "trajectories" / method / f"{seq}.kitti.txt").is_file()
        for kind in ("top_view", "error_vs_length", "rpe_per_axis"):
            png = out / "plots" / f"{seq}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"plots/{seq}_{kind}.png" in report
    # the exported folders are what the runtime loads
    for d in ("model", "model/int8", "model_no_db"):
        odo = Odometer.from_dir(out / d)
        assert odo.manifest.precision == ("int8" if d.endswith("int8") else "fp32")
    assert (out / "train" / "checkpoints" / "final.pt").is_file()
    # issue 20: NEES of the fp32 runtime on the held-out steps, the calibrated scale in the manifests, the plot
    assert math.isfinite(results["dbvio_fp32"]["nees_rot"]) and math.isfinite(results["dbvio_fp32"]["nees_trans"])
    unc = results["uncertainty"]
    from dbvio_runtime.trajectory_io import read_tum

    # every held-out step is in the NEES but those the zero-velocity detector replaced (no network variance)
    assert unc["steps"] + unc["zero_velocity_steps"] == sum(
        len(read_tum(out / "trajectories" / "ground_truth" / f"{s}.tum.txt").times_s) - 1
        for s in results["held_out_sequences"])
    scale = (unc["variance_scale"]["rot"], unc["variance_scale"]["trans"])
    for d in ("model", "model/int8"):
        assert Odometer.from_dir(out / d).manifest.variance_scale == scale
    assert "## Uncertainty (DB-VIO fp32)" in report and unc["plot"] in report
    assert (out / unc["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # issue 17: the standing-still check -- a held-out drive that starts at rest, with and without the detector
    sc = results["static_check"]
    assert sc["sequences"] == ["static_test_car_stops_s3001"]
    for key in ("with_zero_velocity", "network_only", "imu_dead_reckoning_restarted"):
        assert sc[key]["static"]["static_s"] > 0, key
    assert math.isfinite(sc["with_zero_velocity"]["t_rel_pct"]) and math.isfinite(sc["network_only"]["t_rel_pct"])
    det = sc["detector"]
    assert det["still_intervals"] > 0 and 0 <= det["false_flag_intervals"] <= det["flagged_intervals"]
    # held still: wherever the detector fired, the shipped run did not move; the network alone did
    assert sc["with_zero_velocity"]["static"]["path_m"] < sc["network_only"]["static"]["path_m"]
    assert "Standing-still check" in report
    # issue 17: the default world's demo has its out-of-distribution held-out set too (imaging never trained on)
    seq = results["held_out_sequences"][0]
    ood = results["ood"]
    assert ood["sequences"] == {seq: f"ood_{seq}"} and ood["imaging"][f"ood_{seq}"]["family"] == "ood"
    assert results["world"]["imaging"].startswith("none")  # trained on the clean pinhole camera alone
    assert ood["transfer_gap"]["t_rel_pct"] == pytest.approx(
        ood["dbvio_fp32"]["t_rel_pct"] - ood["dbvio_fp32_in_distribution"]["t_rel_pct"])
    assert "## Out-of-distribution imaging (transfer gap)" in report
    # the per-step gap: the same frames' 1-frame errors, paired, with a block-bootstrap interval
    step = ood["per_step_gap"]["trans_cm"]
    assert step["num_sequences"] == 1 and step["mean_b"] - step["mean_a"] == pytest.approx(step["gap"])
    assert step["ci95"][0] <= step["gap"] <= step["ci95"][1] and "Per step (1-frame RPE" in report


def test_mav_plan_keeps_v1_02_windows_apart_and_draws_an_imu_unit():
    """--preset mav: training replays end before the split (the first one starts at rest), held-out ones after."""
    from dbvio_train.data.synthetic import ImuErrorModel
    from dbvio_train.demo import MAV_FULL, MAV_REPLAY_SPLIT_S, dataset_specs

    specs = dataset_specs(MAV_FULL)
    replays = [(split, kw) for split, kw in specs if kw["preset"] == "euroc_replay"]
    assert {kw["preset"] for _, kw in specs} == {"mav_flight", "euroc_replay"}
    for split, kw in replays:
        end = kw["start_s"] + kw["seconds"] * kw.get("speed_scale", 1.0)
        assert (end <= MAV_REPLAY_SPLIT_S) if split == "train" else (kw["start_s"] > MAV_REPLAY_SPLIT_S)
    assert min(kw["start_s"] for split, kw in replays if split == "train") == 1.0
    assert all(isinstance(kw["imu_errors"], ImuErrorModel) for _, kw in specs)
    assert all(kw.get("speed_scale", 1.0) == 1.0 for split, kw in specs if split == "test")
    seeds = [kw["seed"] for _, kw in specs]
    assert len(seeds) == len(set(seeds))


@pytest.mark.slow
def test_quick_mav_demo_end_to_end(tmp_path):
    from dbvio_train.demo_cli import main

    out = tmp_path / "demo_mav"
    assert main(["--out", str(out), "--quick", "--quiet", "--preset", "mav", "--budget-s", "3600"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["preset"] == "mav" and results["steps_per_stage"] == {"frontend": 3, "dual": 2, "age": 2}
    assert set(results["plan"]["methods"]) == {"dbvio_fp32", "dbvio_int8", "imu_dead_reckoning", "zero_motion"}
    assert not (out / "model_no_db").exists()
    for method in results["plan"]["methods"]:
        assert math.isfinite(results[method]["t_rel_pct"]) and math.isfinite(results[method]["ate_rmse_m"])
    assert results["static"]["zero_motion"]["path_m"] == 0.0
    # the held-out flight starts on the ground: the standing-still metric has segments to score
    st = results["static"]
    assert st["dbvio_fp32"]["num_segments"] >= 1 and st["dbvio_fp32"]["speed_median_m_s"] is not None
    assert st["imu_dead_reckoning_restarted"]["static_s"] == st["dbvio_fp32"]["static_s"]
    assert set(results["targets"]) >= {"t_rel_beats_dr", "ate_beats_dr", "r_rel_within_dr_plus_20",
                                       "static_median_le_0.02", "static_no_worse_than_dr"}
    unit = results["imu_units"][results["held_out_sequences"][0]]
    assert unit["model"].startswith("ADIS16448") and len(unit["vibration_hz"]) > 0
    report = (out / "report.md").read_text()
    assert "## Standing still" in report and "w/o DB is" not in report
    # the per-step diagnostic: standing still at the start scores exactly the no-translation reference
    ps = results["per_step"]
    assert set(ps["methods"]) == set(results["plan"]["methods"])
    still = ps["methods"]["zero_motion"]["translation"]
    assert still["path_ratio"] == pytest.approx(0, abs=1e-9) and still["speed_correlation"] is None
    assert still["median_error_m"] == pytest.approx(ps["reference"]["translation"]["median_error_m"])
    assert ps["methods"]["zero_motion"]["rotation"]["median_deg"] == pytest.approx(
        ps["reference"]["rotation"]["median_deg"], abs=1e-6)  # it never rotates either
    assert "## Per step (held-out set)" in report
    seq = results["held_out_sequences"][0]
    assert (out / "plots" / f"{seq}_top_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


#: the quick plans' default-world data (training + held-out) as :func:`world_fingerprint` records
#: them (``tests/data/make_world_fingerprints.py``): the default world must stay what it was when
#: ``--world`` was added (those files hold the data whose SHA-256 digest was pinned then)
WORLD_FINGERPRINTS = Path(__file__).resolve().parent / "data"


@pytest.mark.parametrize("preset", ["car", "mav"])
def test_default_world_data_unchanged(preset):
    from dbvio_train import demo
    from dbvio_train.demo_world import fingerprint_mismatches, world_fingerprint

    train_seqs, test_seqs = demo.make_datasets(demo.PLANS[(preset, True)], 0, progress=False, world="default")
    with np.load(WORLD_FINGERPRINTS / f"default_world_quick_{preset}.npz") as f:
        reference = dict(f)
    assert fingerprint_mismatches(reference, world_fingerprint(train_seqs + test_seqs)) == []


def test_world_fingerprint_tells_a_changed_world_from_rounding():
    """Another seed, a 1 mm shift of the poses or a changed frame are mismatches; last-bit noise
    (what another CPU's BLAS kernels produce) is not."""
    from dbvio_train.data.synthetic.world import make_sequence
    from dbvio_train.demo_world import fingerprint_mismatches, world_fingerprint

    seq = make_sequence("car", seconds=1.0, height=32, width=64, seed=0)
    ref = world_fingerprint([seq])
    assert fingerprint_mismatches(ref, world_fingerprint([seq])) == []
    other = world_fingerprint([make_sequence("car", seconds=1.0, height=32, width=64, seed=1)])
    assert len(fingerprint_mismatches(ref, other)) >= 4

    def perturbed(key, delta):
        got = dict(ref)
        got[key] = got[key] + delta
        return fingerprint_mismatches(ref, got)

    rng = np.random.default_rng(0)
    poses = np.zeros_like(ref["T_world_cam/0"])
    poses[:, :3, 3] = 1e-3
    assert [p.split(":")[0] for p in perturbed("T_world_cam/0", poses)] == ["T_world_cam/0"]
    frame = np.zeros_like(ref["rgb_blocks/0"])
    frame[3, 1, 2, 0] = 1.0  # one 8-pixel block of one frame, one gray level brighter on average
    assert [p.split(":")[0] for p in perturbed("rgb_blocks/0", frame)] == ["rgb_blocks/0"]
    assert perturbed("imu/0", 1e-12 * rng.standard_normal(ref["imu/0"].shape)) == []
    depth = ref["depth_blocks/0"]
    assert perturbed("depth_blocks/0", (np.spacing(depth) * rng.integers(-2, 3, depth.shape)).astype(depth.dtype)) == []
    del ref["imu/0"]
    assert fingerprint_mismatches(ref, world_fingerprint([seq])) == ["imu/0: not in the reference"]


def test_wide_world_specs():
    """--world wide: every sequence wide (appearance, train imaging, mono depth, the platform's IMU unit),
    every third generated car drive stops (held-out too); the OOD set is held-out specs with ood imaging."""
    from dbvio_train.data.synthetic import ImuErrorModel
    from dbvio_train.demo import FULL, MAV_FULL, dataset_specs
    from dbvio_train.demo_world import WIDE_DEPTH, ood_specs, world_settings

    default = dataset_specs(FULL)
    wide = dataset_specs(FULL, world="wide")
    assert [(s, kw["seed"]) for s, kw in wide] == [(s, kw["seed"]) for s, kw in default]
    for _, kw in wide:
        assert kw["imaging"] == "train" and kw["depth_degradation"] == WIDE_DEPTH
        assert isinstance(kw["imu_errors"], ImuErrorModel) and kw["imu_errors"].name == "OXTS RT3003"
        assert kw["appearance"].natural_prob > 0
    presets = [(s, kw["preset"]) for s, kw in wide if kw["preset"].startswith("car")]
    assert presets.count(("train", "car_stops")) == 3 and presets.count(("test", "car_stops")) == 1
    ood = ood_specs(wide, FULL.ood_held_out)
    assert len(ood) == 2 and all(kw["imaging"] == "ood" for kw in ood)
    assert {kw["seed"] for kw in ood} <= {kw["seed"] for s, kw in wide if s == "test"}
    assert world_settings("wide", wide)["motion"]["test"] == {"car_stops": 1, "car": 1, "kitti_replay": 2}
    mav = dataset_specs(MAV_FULL, world="wide")
    assert all(kw["imu_errors"].name.startswith("ADIS16448") for _, kw in mav)
    with pytest.raises(ValueError, match="world"):
        dataset_specs(FULL, world="narrow")


@pytest.mark.parametrize("component,key", [("appearance", "appearance"), ("imaging", "imaging"),
                                           ("depth", "depth_degradation"), ("imu", "imu_errors")])
def test_wide_world_without_one_component(component, key):
    """--wide-without C: C as in the default world (absent from the kwargs), everything else still wide."""
    from dbvio_train.demo import FULL, dataset_specs
    from dbvio_train.demo_world import world_settings

    wide = dataset_specs(FULL, world="wide")
    minus = dataset_specs(FULL, world="wide", without=(component,))
    assert [kw["preset"] for _, kw in minus] == [kw["preset"] for _, kw in wide]
    for (_, kw_w), (_, kw_m) in zip(wide, minus):
        assert key in kw_w and key not in kw_m
        assert {k: v for k, v in kw_w.items() if k != key} == kw_m
    assert world_settings("wide", minus, (component,))["without"] == [component]


def test_wide_world_without_stops_and_bad_components():
    from dbvio_train.demo import FULL, dataset_specs

    no_stops = dataset_specs(FULL, world="wide", without=("stops",))
    assert {kw["preset"] for _, kw in no_stops} == {"car", "kitti_replay"}
    assert all(kw["imaging"] == "train" for _, kw in no_stops)
    with pytest.raises(ValueError, match="components"):
        dataset_specs(FULL, world="wide", without=("weather",))
    with pytest.raises(ValueError, match="wide and mixed worlds only"):
        dataset_specs(FULL, world="default", without=("depth",))


def test_mixed_world_keeps_every_second_training_sequences_images_clean():
    """--world mixed: the wide world with the default world's images (appearance, imaging chain) on every
    second training sequence; motion, IMU unit and depth stay wide there, and the held-out sets are the
    wide world's, so a mixed run is scored on the same sequences as a wide one."""
    from dbvio_train.demo import FULL, dataset_specs
    from dbvio_train.demo_world import CLEAN_IMAGE_KEYS, ood_specs, world_settings

    wide = dataset_specs(FULL, world="wide")
    mixed = dataset_specs(FULL, world="mixed")
    assert [(s, kw["seed"], kw["preset"]) for s, kw in mixed] == [(s, kw["seed"], kw["preset"]) for s, kw in wide]
    train = [(kw_w, kw_m) for (s, kw_w), (_, kw_m) in zip(wide, mixed) if s == "train"]
    for i, (kw_w, kw_m) in enumerate(train):
        if i % 2:
            assert {k: v for k, v in kw_w.items() if k not in CLEAN_IMAGE_KEYS} == kw_m
        else:
            assert kw_w == kw_m
    assert [kw for s, kw in mixed if s == "test"] == [kw for s, kw in wide if s == "test"]
    assert ood_specs(mixed, 2) == ood_specs(wide, 2)
    assert world_settings("mixed", mixed)["clean_image_train_sequences"] == len(train) // 2
    assert world_settings("wide", wide)["clean_image_train_sequences"] == 0


def _quick_frontend_checkpoint(path, config="demo_quick.toml"):
    """A checkpoint of a fresh model of ``config`` (what ``--init-frontend`` reads), and its sha256."""
    from dbvio_runtime.manifest import sha256_file
    from dbvio_train.demo import REPO_CONFIGS
    from dbvio_train.model import DBVIO
    from dbvio_train.train.checkpoint import save_checkpoint
    from dbvio_train.train.config import load_config

    model = DBVIO(load_config(REPO_CONFIGS / config).model_config())
    save_checkpoint({"model": model.state_dict(), "model_config": model.cfg.to_dict()}, path)
    return sha256_file(path)


def test_init_frontend_is_checked_before_any_data(tmp_path):
    """A missing checkpoint, a demo folder without a stage-1 checkpoint, or a front-end of another
    model: a ConfigError before the output folder is even made."""
    from dbvio_train.demo import REPO_CONFIGS, frontend_checkpoint, run_demo
    from dbvio_train.errors import ConfigError

    out = tmp_path / "never"
    with pytest.raises(ConfigError, match="no checkpoint file"):
        run_demo(out, quick=True, progress=False, init_frontend=tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="stage_frontend.pt"):
        run_demo(out, quick=True, progress=False, init_frontend=tmp_path)
    other = tmp_path / "paper.pt"
    _quick_frontend_checkpoint(other, "demo.toml")  # the full demo's model: other encoder widths
    with pytest.raises(ConfigError, match="does not fit the demo_quick.toml model"):
        run_demo(out, quick=True, progress=False, init_frontend=other)
    assert not out.exists()
    demo_dir = tmp_path / "earlier_demo"
    sha = _quick_frontend_checkpoint(demo_dir / "train" / "checkpoints" / "stage_frontend.pt")
    got = frontend_checkpoint(demo_dir, REPO_CONFIGS / "demo_quick.toml")
    assert got == {"path": str((demo_dir / "train" / "checkpoints" / "stage_frontend.pt").resolve()), "sha256": sha}


@pytest.mark.slow
def test_quick_wide_demo_end_to_end(tmp_path):
    """The wide world, with stage 1 started from another run's front-end (the curriculum)."""
    from dbvio_train.demo_cli import main
    from dbvio_train.train.checkpoint import load_checkpoint_dict

    out = tmp_path / "demo_wide"
    sha = _quick_frontend_checkpoint(tmp_path / "fe.pt")
    assert main(["--out", str(out), "--quick", "--quiet", "--world", "wide", "--budget-s", "3600",
                 "--init-frontend", str(tmp_path / "fe.pt")]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["init_frontend"]["sha256"] == sha
    meta = load_checkpoint_dict(out / "train" / "checkpoints" / "stage_frontend.pt")["meta"]
    assert meta["init_frontend"]["sha256"] == sha and meta["init_frontend"]["modules"]
    assert f"Stage 1 started from the trained front-end of `{(tmp_path / 'fe.pt').resolve()}`" in \
        (out / "report.md").read_text()
    w = results["world"]
    assert w["name"] == "wide" and w["imaging"] == "train" and w["depth"].startswith("mono")
    assert w["imu_errors"]["model"] == "OXTS RT3003" and w["appearance"]["natural_prob"] > 0
    assert len(w["dataset_digest"]) == 64 and results["depth_source"] == "mono"
    seq = results["held_out_sequences"][0]
    assert "car_stops" in seq and w["imaging_per_sequence"][seq]["family"] == "train"
    ood = results["ood"]
    assert ood["sequences"] == {seq: f"ood_{seq}"}
    assert ood["imaging"][f"ood_{seq}"]["family"] == "ood"
    assert ood["dbvio_fp32_in_distribution"]["per_sequence"][seq]["t_rel_pct"] == \
        results["dbvio_fp32"]["per_sequence"][seq]["t_rel_pct"]
    gap = ood["transfer_gap"]["t_rel_pct"]
    assert math.isfinite(gap)
    assert gap == pytest.approx(ood["dbvio_fp32"]["t_rel_pct"] - ood["dbvio_fp32_in_distribution"]["t_rel_pct"])
    # the held-out car_stops drive starts at rest: the standing-still metric scores it, in and out of distribution
    assert results["static"]["dbvio_fp32"]["num_segments"] >= 1 and ood["static"]["num_segments"] >= 1
    assert (out / "data" / f"ood_{seq}" / "mav0" / "depth0" / "data.csv").is_file()
    report = (out / "report.md").read_text()
    assert "## Out-of-distribution imaging (transfer gap)" in report and "DB-VIO fp32 (OOD imaging)" in report
    assert "World: `wide`" in report and "## Standing still" in report


def test_static_check_scores_the_detector_against_the_ground_truth():
    """demo_static: still intervals caught, and the true motion zeroed on the intervals flagged while moving."""
    import numpy as np

    from dbvio_train.demo_static import detector_quality, pooled_quality

    t = np.arange(6) * 0.1
    T = np.repeat(np.eye(4)[None], 6, axis=0)
    T[3:, 0, 3] = [0.05, 0.15, 0.25]  # still for three intervals, then 0.5, 1.0, 1.0 m/s
    flags = np.array([True, True, True, False, False])  # the third (0.05 m at 0.5 m/s) flagged wrongly
    q = detector_quality(t, T, flags)
    assert (q["still_intervals"], q["flagged_intervals"], q["caught_intervals"]) == (2, 3, 2)
    assert q["caught_fraction"] == 1.0 and q["false_flag_intervals"] == 1
    assert q["true_motion_zeroed_m"] == pytest.approx(0.05) and q["fastest_false_flag_m_s"] == pytest.approx(0.5)
    pooled = pooled_quality({"a": q, "b": detector_quality(t, T, np.zeros(5, bool))})
    assert (pooled["still_intervals"], pooled["caught_intervals"], pooled["false_flag_intervals"]) == (4, 2, 1)
    assert pooled["caught_fraction"] == 0.5
    with pytest.raises(ValueError, match="frame intervals"):
        detector_quality(t, T, flags[:3])
