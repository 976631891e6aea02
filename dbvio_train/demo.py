"""``dbvio-demo --out DIR [--quick] [--preset car|mav]``: the main job, end to end on the embedded synthetic world.

``--preset car`` (default) is the KITTI half of the paper, described below; ``--preset mav`` the
EuRoC half: rooms flown with generated MAV motion (take-off, hover, slow and aggressive phases)
and replayed real EuRoC V1_02 motion (training windows before 50 s of the recording, speed-
randomised; the held-out window after it), 20 Hz camera, 200 Hz ADIS16448-grade IMU with drawn
initial biases, scale factors, misalignment and camera-IMU clock shift (one unit for the
platform, as EuRoC has one IMU) plus per-sequence turn-on repeatability and rotor vibration
(recorded per sequence in results.json), the paper's EuRoC three-stage schedule
(``configs/demo_mav.toml``), t_rel / r_rel over 20-110 m segments as the paper does for EuRoC.
Both report the standing-still metric (:mod:`dbvio_train.eval.static`).

1. **Data**: synthetic car drives and windows of replayed real KITTI 00 motion (``../shared/data``),
   rendered RGB + EuRoC-grade IMU with a 0.05 m/s^2 accelerometer bias, and the depth a car rig
   has: a right camera 0.54 m to the right (KITTI's baseline) and the runtime's SGBM stereo depth
   (``--depth-source rendered``: the exact rendered depth, the MAV demo's default); training
   and held-out sequences differ in scene (seed) and trajectory (seed / disjoint replay windows).
   The training sequences are speed-randomised -- the i-th car / replay sequence moves at
   0.5x ... 1.3x its generated / recorded speed -- so that the few training scenes cover slow
   and fast driving; held-out sequences keep their speed.  (Without it, the held-out slow drive
   ``car_s1002``, slower than every training drive, came out at t_rel 36 %: the front-end had
   learned the training speeds, not speed.)  The held-out sequences are written in EuRoC layout
   to ``DIR/data/`` (stereo: cam0 and cam1, no depth0, so ``dbvio-run`` computes the depth).
2. **Training** (``configs/demo.toml``): the paper's staged schedule, shortened -- front-end with
   the single LSTM, then the frozen front-end with the dual LSTMs + AGE, then the "w/o DB"
   ablation: the single LSTM trained as long on the same frozen front-end.
3. **Export**: ``DIR/model`` (DB-VIO fp32, with ``DIR/model/int8``) and ``DIR/model_no_db``.
4. **Runtime**: ``dbvio_runtime`` runs every held-out sequence in a subprocess where importing
   torch or the training package fails -- the numbers are the deployed odometer's.
5. **Baseline**: IMU-only dead reckoning of the same noisy IMU, from the true initial pose and
   velocity.
6. **Report**: ``DIR/results.json``, ``DIR/report.md`` (table in the paper's format, plots),
   trajectories (TUM and KITTI) in ``DIR/trajectories``.
7. **Uncertainty** (models with ``predict_uncertainty``): the exported variances are calibrated
   by one global factor per block on training sequences (runtime, in-process), recorded in the
   manifests; on the held-out runs (``dbvio-run --steps-out``) the report gives the average NEES
   per step (``results.json``: ``dbvio_fp32.nees_rot`` / ``nees_trans``, target 1.5-6 = 0.5-2 x
   3 dof), a sigma-vs-error plot and the health flags raised (:mod:`dbvio_train.eval.consistency`).
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbvio_runtime.geometry import se3_inverse, se3_relative, se3_to_rotvec_trans
from dbvio_runtime.ort_cache import write_json_atomic
from dbvio_train.errors import ConfigError, TrainingError
from dbvio_train.eval.tables import mean_or_none

REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
METHODS = ("dbvio_fp32", "dbvio_int8", "no_db", "imu_dead_reckoning")
METHOD_LABELS = {
    "dbvio_fp32": "DB-VIO (runtime, fp32)",
    "dbvio_int8": "DB-VIO (runtime, int8)",
    "no_db": "w/o DB (single LSTM)",
    "imu_dead_reckoning": "IMU dead reckoning",
    "zero_motion": "Standing still at the true start (reference)",
}
#: a guard the runtime subprocess runs first: any import of torch or the training side fails
TORCH_FREE_GUARD = (
    "import sys\n"
    "for _m in ('torch', 'dbvio_train', 'export', 'onnx'):\n"
    "    sys.modules[_m] = None\n"
)


@dataclass(frozen=True)
class DemoPlan:
    """What the demo generates and how it scores (full and ``--quick``)."""

    config: str
    height: int
    width: int
    train_car: int
    train_replay: int
    train_seconds: float
    test_car: int
    test_replay: int
    test_seconds: float
    lengths_m: tuple[float, ...]
    acc_bias_m_s2: float = 0.05
    calibration_pairs: int = 32
    #: speed randomisation of the training sequences only: the i-th car / replay sequence has
    #: its motion scaled by a factor spread evenly over this range (held-out ones: 1.0)
    train_speed_scales: tuple[float, float] = (0.5, 1.3)
    #: wall-clock budget of the whole demo (None: train the configured steps whatever they cost).
    #: Training gets what is left after the data and ``reserve_s`` (export + runtime evaluation,
    #: with room for a CPU a few times slower: results.json's ``timings_s`` records what each
    #: part took on the machine it ran on); on a machine where
    #: the configured steps would not fit, every stage is shortened by one factor
    #: (:mod:`dbvio_train.train.budget`), recorded in results.json
    budget_s: float | None = None
    reserve_s: float = 150.0
    #: training sequences (evenly picked) the variance scale is calibrated on (~2 s of runtime each)
    uncertainty_calibration_sequences: int = 6
    #: ``--depth-source stereo``: every sequence also renders a right camera this far to the right
    #: (KITTI's 0.54 m), the model trains on StereoDepthSource depth instead of rendered depth, and
    #: the held-out sequences are written without depth0, so dbvio-run computes stereo depth (cam0/cam1)
    stereo_baseline_m: float | None = None
    #: "car" (generated drives + KITTI 00 replays) or "mav" (generated flights + EuRoC V1_02 replays);
    #: ``train_car`` / ``test_car`` count the generated sequences, ``*_replay`` the replays
    preset: str = "car"
    #: the rows of the table (the runtime's models and the dead-reckoning baseline)
    methods: tuple[str, ...] = METHODS
    #: seconds of a replay sequence (None: ``train_seconds`` / ``test_seconds``)
    train_replay_seconds: float | None = None
    test_replay_seconds: float | None = None
    #: how many held-out sequences (evenly picked) are rendered again with the out-of-distribution
    #: imaging family (:func:`dbvio_train.demo_world.ood_specs`; every world and depth source: with
    #: stereo depth both cameras go through that imaging chain)
    ood_held_out: int = 2
    #: extra ``reserve_s`` for running DB-VIO fp32 on the OOD set after training
    ood_reserve_s: float = 40.0
    #: held-out sequences of the preset's stopping motion, scored with and without the runtime's
    #: zero-velocity detector (:mod:`dbvio_train.demo_static`), and the ``reserve_s`` they add
    static_held_out: int = 1
    static_reserve_s: float = 20.0


FULL = DemoPlan("demo.toml", 64, 128, train_car=7, train_replay=7, train_seconds=30.0, test_car=2, test_replay=2,
                test_seconds=60.0, lengths_m=(100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0),
                budget_s=900.0)
QUICK = DemoPlan("demo_quick.toml", 32, 64, train_car=1, train_replay=1, train_seconds=5.0, test_car=1,
                 test_replay=0, test_seconds=12.0, lengths_m=(10.0, 20.0, 30.0, 40.0), calibration_pairs=4,
                 uncertainty_calibration_sequences=1)
MAV_FULL = DemoPlan("demo_mav.toml", 64, 128, train_car=6, train_replay=6, train_seconds=30.0, test_car=2,
                    test_replay=1, test_seconds=60.0, lengths_m=(20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0,
                                                                110.0),
                    acc_bias_m_s2=0.0, budget_s=900.0, preset="mav",
                    methods=("dbvio_fp32", "dbvio_int8", "imu_dead_reckoning", "zero_motion"),
                    train_replay_seconds=20.0, test_replay_seconds=28.0)
MAV_QUICK = DemoPlan("demo_mav_quick.toml", 32, 64, train_car=1, train_replay=1, train_seconds=5.0, test_car=1,
                     test_replay=0, test_seconds=12.0, lengths_m=(2.0, 4.0, 6.0, 8.0), calibration_pairs=4,
                     uncertainty_calibration_sequences=1, acc_bias_m_s2=0.0, preset="mav",
                     methods=("dbvio_fp32", "dbvio_int8", "imu_dead_reckoning", "zero_motion"))
PLANS = {("car", False): FULL, ("car", True): QUICK, ("mav", False): MAV_FULL, ("mav", True): MAV_QUICK}
#: replayed KITTI 00 windows: training ones start before this (s), held-out ones after it
REPLAY_SPLIT_S = 320.0
#: replayed EuRoC V1_02 windows (83.5 s): training ones end before this (s), held-out ones start after it
MAV_REPLAY_SPLIT_S = 50.0
MAV_TEST_REPLAY_START_S = 52.0


def _noise(seed: int, bias_m_s2: float):
    from dbvio_train.data.synthetic.imu_synth import ImuNoise

    d = np.random.default_rng(10_000 + seed).normal(size=3)
    return ImuNoise(acc_bias_init_m_s2=tuple(float(x) for x in d * (bias_m_s2 / np.linalg.norm(d))))


def _speed_scale(plan: DemoPlan, i: int, n: int) -> float:
    """Speed factor of the i-th of n training sequences of a kind (evenly over the plan's range)."""
    lo, hi = plan.train_speed_scales
    f = 0.0 if n == 1 else i / (n - 1)
    return float(lo * (1.0 - f) + hi * f)


def _mav_specs(plan: DemoPlan, seed: int) -> list[tuple[str, dict[str, Any]]]:
    """Generated flights and V1_02 replay windows; the first training replay starts at rest (1 s in).

    One ADIS16448-grade unit (with rotor vibration) is the platform's IMU in every sequence, as one
    IMU is in all of EuRoC's: its initial biases, scale, misalignment and clock shift are drawn
    once, each sequence adds its turn-on repeatability, vibration tones, random walk and noise.
    (With a new unit per sequence -- a new 0.7 deg/s-sigma gyro bias each time -- the model's
    r_rel followed dead reckoning's, ~900 deg/km, in the first full run.)
    """
    from dbvio_train.data.synthetic import ImuErrorModel

    imu = {"imu_errors": ImuErrorModel.adis16448(vibration=True).on_platform(unit_seed=seed + 17)}
    rs_train = plan.train_replay_seconds or plan.train_seconds
    rs_test = plan.test_replay_seconds or plan.test_seconds
    specs: list[tuple[str, dict[str, Any]]] = []
    for i in range(plan.train_car):
        specs.append(("train", dict(preset="mav_flight", seed=seed + 1 + i, seconds=plan.train_seconds,
                                    speed_scale=_speed_scale(plan, i, plan.train_car), **imu)))
    for i in range(plan.train_replay):
        scale = _speed_scale(plan, i, plan.train_replay)
        room = MAV_REPLAY_SPLIT_S - 1.0 - rs_train * scale  # recording time left for the window's start
        start = 1.0 + (0.0 if plan.train_replay == 1 else room * i / (plan.train_replay - 1))
        specs.append(("train", dict(preset="euroc_replay", seed=seed + 101 + i, seconds=rs_train, start_s=start,
                                    speed_scale=scale, **imu)))
    for i in range(plan.test_car):
        specs.append(("test", dict(preset="mav_flight", seed=seed + 1001 + i, seconds=plan.test_seconds, **imu)))
    for i in range(plan.test_replay):
        specs.append(("test", dict(preset="euroc_replay", seed=seed + 2001 + i, seconds=rs_test,
                                   start_s=MAV_TEST_REPLAY_START_S, **imu)))
    for split, kw in specs:
        if kw.get("start_s") is None:
            continue
        end = kw["start_s"] + kw["seconds"] * kw.get("speed_scale", 1.0)
        if (split == "train" and end > MAV_REPLAY_SPLIT_S) or (split == "test" and kw["start_s"] < MAV_REPLAY_SPLIT_S):
            raise ConfigError(f"{split} replay window {kw} crosses the V1_02 split at {MAV_REPLAY_SPLIT_S} s")
    return specs


def dataset_specs(plan: DemoPlan, seed: int = 0, world: str = "default",
                  without: tuple[str, ...] = ()) -> list[tuple[str, dict[str, Any]]]:
    """``(split, make_sequence kwargs)`` of every demo sequence; checks the splits are disjoint.

    Training sequences are speed-randomised (``plan.train_speed_scales``); held-out ones keep
    the motion as generated / recorded.  ``world``, ``without``: see :mod:`dbvio_train.demo_world`.
    """
    from dbvio_train.demo_world import world_specs

    return world_specs(_plan_specs(plan, seed), plan.preset, world, seed, without)


def _plan_specs(plan: DemoPlan, seed: int) -> list[tuple[str, dict[str, Any]]]:
    if plan.preset == "mav":
        return _mav_specs(plan, seed)
    specs: list[tuple[str, dict[str, Any]]] = []
    for i in range(plan.train_car):
        specs.append(("train", dict(preset="car", seed=seed + 1 + i, seconds=plan.train_seconds,
                                    speed_scale=_speed_scale(plan, i, plan.train_car))))
    for i in range(plan.train_replay):
        specs.append(("train", dict(preset="kitti_replay", seed=seed + 101 + i, seconds=plan.train_seconds,
                                    start_s=5.0 + i * (plan.train_seconds + 5.0),
                                    speed_scale=_speed_scale(plan, i, plan.train_replay))))
    for i in range(plan.test_car):
        specs.append(("test", dict(preset="car", seed=seed + 1001 + i, seconds=plan.test_seconds)))
    for i in range(plan.test_replay):
        specs.append(("test", dict(preset="kitti_replay", seed=seed + 2001 + i, seconds=plan.test_seconds,
                                   start_s=REPLAY_SPLIT_S + 5.0 + i * (plan.test_seconds + 2.0))))
    for split, kw in specs:
        recorded_s = kw["seconds"] * kw.get("speed_scale", 1.0)  # of the KITTI recording a replay covers
        if kw.get("start_s") is not None and split == "train" and kw["start_s"] + recorded_s > REPLAY_SPLIT_S:
            raise ConfigError(f"training replay window {kw} overlaps the held-out part of KITTI 00")
    return specs


#: the DGF depth each preset's demo trains and runs on by default: one the device has.  A car rig
#: (KITTI: two cameras 0.54 m apart) has stereo; the MAV demo keeps exact rendered depth (a depth
#: sensor without noise) until its translation is learned at all (README, the MAV demo).
DEFAULT_DEPTH_SOURCE = {"car": "stereo", "mav": "rendered"}
DEPTH_SOURCES = ("stereo", "rendered")
#: the stereo rig of ``depth_source="stereo"`` (KITTI's baseline); the demo's peers and
#: ``benchmarks/peers.py --depth stereo`` render the same one
STEREO_BASELINE_M = 0.54


def plan_for_depth(plan: DemoPlan, depth_source: str) -> DemoPlan:
    """``plan`` with the right camera that ``depth_source`` needs (stereo), else unchanged."""
    from dataclasses import replace

    return replace(plan, stereo_baseline_m=STEREO_BASELINE_M) if depth_source == "stereo" else plan


def resolve_depth_source(preset: str, world: str, depth_source: str | None,
                         wide_without: tuple[str, ...] = ()) -> str:
    """``--depth-source`` (None: the preset's default) for ``world``; the wide worlds bring their own
    monocular-like depth (``rendered`` with ``--wide-without depth``), so only the default world
    takes one (:class:`ConfigError` otherwise)."""
    if depth_source is not None and depth_source not in DEPTH_SOURCES:
        raise ConfigError(f"depth_source must be one of {DEPTH_SOURCES}, got {depth_source!r}")
    if world != "default":
        if depth_source is not None:
            raise ConfigError(f"--world {world} brings its own depth (monocular-like); --depth-source "
                              f"{depth_source} is for the default world")
        return "rendered" if "depth" in wide_without else "mono"
    return DEFAULT_DEPTH_SOURCE.get(preset, "rendered") if depth_source is None else depth_source


def _render(plan: DemoPlan, name: str, kw: dict[str, Any], depth: bool = True, **sequence_kwargs: Any):
    """One demo sequence, rendered now (the renderer's cache keeps the frames): every frame, the
    right camera's too, and (``depth``) the depth maps -- stereo matching is most of a stereo
    sequence's cost, and here it runs on :func:`_render_many`'s threads."""
    from dbvio_train.data.synthetic import make_sequence

    stereo = {} if plan.stereo_baseline_m is None else {"stereo_baseline_m": plan.stereo_baseline_m,
                                                        "stereo_depth": True}
    seq = make_sequence(height=plan.height, width=plan.width, noise=_noise(kw["seed"], plan.acc_bias_m_s2),
                        name=name, **kw, **stereo, **sequence_kwargs)
    right = getattr(seq, "load_right_rgb", None)
    for i in range(len(seq.times_s)):
        seq.load_rgb(i)
        if right is not None:
            right(i)
        if depth:
            seq.load_depth(i)
    return seq


def _render_many(plan: DemoPlan, jobs: list[tuple[str, dict[str, Any]]], desc: str, progress: bool,
                 depth: bool = True, **sequence_kwargs: Any) -> list:
    """``_render`` of every ``(name, kwargs)`` job, in order, on up to two threads.

    Why: rendering is NumPy and OpenCV work that releases the GIL, and the demo's data stage
    otherwise leaves the second core idle.  Every sequence is deterministic from its own seed,
    so the frames do not depend on the order or the thread (the default world's digest test
    pins them)."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    from dbvio_runtime.cpu import physical_cores

    workers = max(1, min(2, physical_cores(), len(jobs)))
    with ThreadPoolExecutor(workers) as pool, tqdm(total=len(jobs), desc=desc, unit="seq",
                                                   disable=not progress) as bar:
        futures = [pool.submit(_render, plan, name, kw, depth, **sequence_kwargs) for name, kw in jobs]
        out = []
        for f in futures:
            out.append(f.result())
            bar.update(1)
    return out


def make_datasets(plan: DemoPlan, seed: int = 0, progress: bool = True, world: str = "default",
                  without: tuple[str, ...] = (), **sequence_kwargs: Any) -> tuple[list, list]:
    """Training and held-out synthetic sequences (disjoint scenes, trajectories and replay windows).

    ``sequence_kwargs`` go to every ``make_sequence`` call (dbvio-study's depth rows pass
    ``depth_degradation``)."""
    specs = dataset_specs(plan, seed, world, without)
    seqs = _render_many(plan, [(f"{split}_{kw['preset']}_s{kw['seed']}", kw) for split, kw in specs],
                        "data: render", progress, **sequence_kwargs)
    return ([s for (split, _), s in zip(specs, seqs) if split == "train"],
            [s for (split, _), s in zip(specs, seqs) if split != "train"])


def make_ood_sequences(plan: DemoPlan, seed: int = 0, progress: bool = True, world: str = "default",
                       without: tuple[str, ...] = ()) -> list:
    """The out-of-distribution held-out set: ``plan.ood_held_out`` of ``world``'s held-out sequences
    rendered again with the ``"ood"`` imaging family (same trajectory, scene and IMU), named
    ``ood_test_...``.  Its settings are outside the wide world's ranges, and the default world
    trains on the clean pinhole camera alone, so in either world no training sequence had them."""
    from dbvio_train.demo_world import ood_specs

    specs = ood_specs(dataset_specs(plan, seed, world, without), plan.ood_held_out)
    return _render_many(plan, [(f"ood_test_{kw['preset']}_s{kw['seed']}", kw) for kw in specs],
                        "data: render OOD", progress, depth=False)  # only dbvio-run reads them


def _steps_run(cfg: Any, cuts: list[dict[str, Any]]) -> dict[str, int]:
    """Optimiser steps each stage ran: its epochs x steps, or fewer epochs where the budget ended it early."""
    epochs = {c["stage"]: c["after_epoch"] + 1 for c in cuts}
    return {s.name: epochs.get(s.name, s.epochs) * (s.steps_per_epoch or 0) for s in cfg.stages}


def _calibration(train_seqs: list, cfg, n_pairs: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pre-processed ``(rgb_pair, depth_pair)`` calibration inputs for int8, from training frames."""
    from dbvio_runtime.preprocess import preprocess_depth, preprocess_rgb

    out = []
    rng = np.random.default_rng(0)
    for _ in range(n_pairs):
        seq = train_seqs[int(rng.integers(len(train_seqs)))]
        i = int(rng.integers(len(seq.times_s) - 1))
        rgb = np.concatenate([preprocess_rgb(seq.load_rgb(j), cfg.height, cfg.width) for j in (i, i + 1)])
        dep = np.concatenate([preprocess_depth(seq.load_depth(j), cfg.height, cfg.width, cfg.depth_normalisation)
                              for j in (i, i + 1)])
        out.append((rgb, dep))
    return out


def run_runtime(model_dir: Path, seq_dir: Path, out_tum: Path, steps_csv: Path | None = None,
                zero_velocity: bool = True) -> None:
    """``dbvio-run`` in a subprocess that cannot import torch or the training code (``steps_csv``:
    also its per-step log, ``--steps-out``; ``zero_velocity=False``: ``--no-zero-velocity``)."""
    extra = ([] if steps_csv is None else ["--steps-out", str(steps_csv)]) + ([] if zero_velocity else
                                                                             ["--no-zero-velocity"])
    code = TORCH_FREE_GUARD + (
        "from dbvio_runtime.cli import main\n"
        f"sys.exit(main([{str(model_dir)!r}, {str(seq_dir)!r}, '--out', {str(out_tum)!r}, '--quiet', *{extra!r}]))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _calibrate_uncertainty(model_dir: Path, train_seqs: list, n: int) -> dict[str, Any] | None:
    """Calibrate the variance scale on ``n`` evenly picked training sequences and record it in the fp32
    and int8 manifests (the int8 graphs get the fp32 factors: same heads, int8 weights); None
    for a model without uncertainty heads."""
    from dbvio_runtime.manifest import Manifest
    from dbvio_train.eval.consistency import calibrate_on_sequences
    from dbvio_export.uncertainty import set_variance_scale

    if not Manifest.load(model_dir, verify=False).logvar_outputs:
        return None
    pick = sorted({int(round(x)) for x in np.linspace(0, len(train_seqs) - 1, max(1, min(n, len(train_seqs))))})
    cal = calibrate_on_sequences(model_dir, [train_seqs[i] for i in pick])
    for d in (model_dir, model_dir / "int8"):
        if (d / "manifest.json").is_file():
            set_variance_scale(d, cal["rot"], cal["trans"], cal)
    return cal


def _uncertainty_results(out: Path, per_seq: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                         calibration: dict[str, Any] | None) -> dict[str, Any]:
    """NEES on the held-out runs (pooled and per sequence), the sigma-vs-error plot, the flags raised."""
    from dbvio_runtime.steplog import status_names
    from dbvio_train.eval.consistency import summary
    from dbvio_train.eval.plots import plot_sigma_vs_error

    from dbvio_runtime.health import StepStatus

    err = np.concatenate([v[0] for v in per_seq.values()])
    var = np.concatenate([v[1] for v in per_seq.values()])
    status = np.concatenate([v[2] for v in per_seq.values()])
    # a zero-velocity step's motion and variance are the detector's (zero), not the network's: not in the
    # NEES (status has the stream's first frame too, err / var start at the second)
    net_of = {name: (st[-len(e):] & int(StepStatus.ZERO_VELOCITY)) == 0 for name, (e, _, st) in per_seq.items()}
    net = np.concatenate(list(net_of.values()))
    res = summary(err[net], var[net])
    res["zero_velocity_steps"] = int((~net).sum())
    scale = (calibration["rot"], calibration["trans"]) if calibration else (1.0, 1.0)
    # the variances were multiplied by the scale, so the uncalibrated NEES is the calibrated one times it
    res["nees_rot_uncalibrated"], res["nees_trans_uncalibrated"] = res["nees_rot"] * scale[0], res["nees_trans"] * scale[1]
    res["variance_scale"] = {"rot": scale[0], "trans": scale[1]}
    res["calibration"] = calibration
    res["per_sequence"] = {name: summary(e[net_of[name]], v[net_of[name]]) for name, (e, v, _) in per_seq.items()}
    plot = plot_sigma_vs_error(out / "plots" / "uncertainty_sigma_vs_error.png", np.sqrt(var), err,
                               title="DB-VIO fp32, held-out steps: predicted sigma vs actual error")
    res["plot"] = str(plot.relative_to(out))
    names, counts = np.unique([status_names(int(v)) for v in status], return_counts=True)
    res["status_counts"] = {str(k): int(c) for k, c in zip(names, counts)}
    return res


def _dead_reckoning(seq) -> np.ndarray:
    from dbvio_train.baselines import imu_dead_reckoning, initial_velocity

    T_wb = seq.T_world_cam @ se3_inverse(seq.T_bc)
    v0 = initial_velocity(seq.times_s[:3], T_wb[:3, :3, 3])
    return imu_dead_reckoning(seq.imu, seq.times_s, T_wb[0], v0, seq.T_bc)


#: the scores a method keeps per held-out sequence in ``results.json``
SCORE_KEYS = ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m", "num_segments")


def method_entry(per: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """A method's entry in ``results.json`` from its per-sequence scores (``evaluate_sequence``):
    the means over the sequences (None where a sequence lacks the metric) and the scores per sequence."""
    return {"t_rel_pct": mean_or_none([v["t_rel_pct"] for v in per.values()]),
            "r_rel_deg_per_km": mean_or_none([v["r_rel_deg_per_km"] for v in per.values()]),
            "ate_rmse_m": float(np.mean([v["ate_rmse_m"] for v in per.values()])),
            "ate_se3_rmse_m": mean_or_none([v["ate_se3_rmse_m"] for v in per.values()]),
            "per_sequence": {s: {k: v[k] for k in SCORE_KEYS} for s, v in per.items()}}


def _static_results(static: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The standing-still metric per method: pooled over the held-out sequences, and per sequence.

    ``imu_dead_reckoning_restarted`` is dead reckoning from the true state at each static
    segment's start (the target's baseline); ``imu_dead_reckoning`` the table's run from the
    sequence start.
    """
    from dbvio_train.eval.static import STATIC_SPEED_M_S, TARGET_MEDIAN_SPEED_M_S, combine_static_motion

    out: dict[str, Any] = {"threshold_m_s": STATIC_SPEED_M_S, "target_median_m_s": TARGET_MEDIAN_SPEED_M_S}
    for m, per in static.items():
        out[m] = {**combine_static_motion(list(per.values())).summary(),
                  "per_sequence": {s: v.summary() for s, v in per.items()}}
    return out


def _mav_targets(results: dict[str, Any]) -> dict[str, Any]:
    """The MAV demo's targets on the held-out sequences, per sequence and on the averages.

    Beat IMU dead reckoning from the true state in t_rel and ATE; r_rel no worse than dead
    reckoning's + 20 deg/km; standing still: median speed <= 0.02 m/s and no worse than dead
    reckoning restarted from the true state over the same segments.  Beside them (not targets of the
    issue, but the honest check in a room): t_rel and ATE against an estimate that never moves,
    which the room's size bounds -- dead reckoning with datasheet turn-on biases is easy to beat.
    """
    db, dr = results["dbvio_fp32"], results["imu_dead_reckoning"]

    def better(a, b):
        return None if a is None or b is None else bool(a < b)

    per = {}
    for s, v in db["per_sequence"].items():
        w = dr["per_sequence"][s]
        per[s] = {"t_rel_beats_dr": better(v["t_rel_pct"], w["t_rel_pct"]),
                  "ate_beats_dr": better(v["ate_rmse_m"], w["ate_rmse_m"]),
                  "r_rel_within_dr_plus_20": None if v["r_rel_deg_per_km"] is None or w["r_rel_deg_per_km"] is None
                  else bool(v["r_rel_deg_per_km"] <= w["r_rel_deg_per_km"] + 20.0)}
    st, st_dr = results["static"]["dbvio_fp32"], results["static"]["imu_dead_reckoning_restarted"]
    med, med_dr = st["speed_median_m_s"], st_dr["speed_median_m_s"]
    return {
        "per_sequence": per,
        "t_rel_beats_dr": better(db["t_rel_pct"], dr["t_rel_pct"]),
        "ate_beats_dr": better(db["ate_rmse_m"], dr["ate_rmse_m"]),
        "r_rel_within_dr_plus_20": bool(db["r_rel_deg_per_km"] <= dr["r_rel_deg_per_km"] + 20.0),
        "static_median_le_0.02": None if med is None else bool(med <= results["static"]["target_median_m_s"]),
        "static_no_worse_than_dr": None if med is None or med_dr is None else bool(med <= med_dr),
        **({"t_rel_beats_zero_motion": better(db["t_rel_pct"], results["zero_motion"]["t_rel_pct"]),
            "ate_beats_zero_motion": better(db["ate_rmse_m"], results["zero_motion"]["ate_rmse_m"])}
           if "zero_motion" in results else {}),
    }


def _per_step_results(gt: dict[str, np.ndarray], est: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Frame-to-frame rotation and translation of every method on the held-out set, beside predicting no
    motion (:mod:`dbvio_train.eval.per_step`): whether a method measures each step or outputs a typical one."""
    from dbvio_train.eval import per_step

    return {"reference": {"rotation": per_step.no_rotation_reference(gt),
                          "translation": per_step.no_translation_reference(gt)},
            "methods": {m: {"rotation": per_step.rotation_per_step(gt, e),
                            "translation": per_step.translation_per_step(gt, e)} for m, e in est.items()}}


def _per_step_report(results: dict) -> list[str]:
    from dbvio_train.eval.per_step import per_step_table

    ps = results.get("per_step")
    if not ps:
        return []
    rows = {METHOD_LABELS.get(m, m): v for m, v in ps["methods"].items()}
    return ["## Per step (held-out set)", "",
            "Frame-to-frame errors pooled over the held-out sequences: RPE (1 frame) rotation and translation, the "
            "estimated over the true path, and the correlation of the estimated step lengths with the true ones "
            "(near 0: a typical speed, not a measured one).", "", per_step_table(ps["reference"], rows), ""]


def _write_trajectories(out: Path, name: str, times_s: np.ndarray, T: np.ndarray) -> None:
    from dbvio_runtime.trajectory_io import write_kitti, write_tum

    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / f"{name}.tum.txt", times_s, T)
    write_kitti(out / f"{name}.kitti.txt", T)


def _environment() -> dict[str, Any]:
    """The machine the numbers come from (they differ per CPU kind)."""
    import os
    import platform

    from dbvio_runtime import cpu

    return {"cpu": cpu.cpu_model(), "cpu_count": os.cpu_count(), "physical_cores": cpu.physical_cores(),
            "cpu_flags": cpu.reported_flags(), "python": platform.python_version()}


def _static_report(results: dict) -> list[str]:
    """The standing-still section (and the MAV targets) of report.md."""
    st = results["static"]

    def f(v, d=3):
        return "–" if v is None else f"{v:.{d}f}"

    rows = [m for m in st if isinstance(st[m], dict) and "speed_median_m_s" in st[m]]
    lines = ["## Standing still", "",
             f"Frame intervals where the ground truth moves less than {st['threshold_m_s'] * 100:g} cm/s, pooled over "
             "the held-out sequences: the estimate's speed there and the path it accumulates. Dead reckoning "
             "(restarted) starts from the true state at each static segment; target: median <= "
             f"{st['target_median_m_s']:g} m/s and no worse than it.", "",
             "| method | static s | segments | speed median (m/s) | p95 (m/s) | path (m) |", "|---|---:|---:|---:|---:|---:|"]
    for m in rows:
        v = st[m]
        label = METHOD_LABELS.get(m, "IMU dead reckoning (restarted at each static segment)")
        lines.append(f"| {label} | {v['static_s']:.1f} | {v['num_segments']} | {f(v['speed_median_m_s'])} | "
                     f"{f(v['speed_p95_m_s'])} | {f(v['path_m'])} |")
    lines.append("")
    sc = results.get("static_check")
    if sc:
        d = sc["detector"]
        lines += [f"Standing-still check ({', '.join(sc['sequences'])}: the preset's stopping motion, held out), "
                  "DB-VIO fp32 with the runtime's zero-velocity detector (as shipped) and without it:", "",
                  "| run | static s | speed median (m/s) | p95 (m/s) | path (m) | t_rel (%) | ATE (m) |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for key, label in (("with_zero_velocity", "with zero-velocity detection"),
                           ("network_only", "network only (`--no-zero-velocity`)"),
                           ("imu_dead_reckoning_restarted", "IMU dead reckoning (restarted)")):
            v = sc[key]["static"]
            lines.append(f"| {label} | {v['static_s']:.1f} | {f(v['speed_median_m_s'])} | {f(v['speed_p95_m_s'])} | "
                         f"{f(v['path_m'])} | {f(sc[key].get('t_rel_pct'), 2)} | {f(sc[key].get('ate_rmse_m'), 2)} |")
        lines += ["", f"Detector against the ground truth: {d['flagged_intervals']} intervals flagged, "
                  f"{f(d['caught_fraction'], 2)} of the {d['still_intervals']} still ones caught, "
                  f"{d['false_flag_intervals']} flagged while moving ({d['true_motion_zeroed_m']:.2f} m of true motion "
                  f"zeroed, fastest {f(d['fastest_false_flag_m_s'], 2)} m/s). Target met: "
                  f"{'n/a' if sc['meets_target'] is None else ('yes' if sc['meets_target'] else 'NO')}.", ""]
    if "targets" in results:
        lines += ["Targets (DB-VIO fp32, held-out averages): " + ", ".join(
            f"{k} {'yes' if v else ('n/a' if v is None else 'NO')}" for k, v in results["targets"].items()
            if k != "per_sequence") + ".", ""]
    return lines


def _report(out: Path, plan: DemoPlan, results: dict, table: str, plots: dict[str, list[str]], timings: dict,
            commit: str, argv: list[str]) -> None:
    held_out = (f"Held-out synthetic sequences ({plan.test_seconds:.0f} s each, 10 Hz camera, 100 Hz IMU with EuRoC "
                f"ADIS16448 noise and a {plan.acc_bias_m_s2} m/s^2 accelerometer bias).")
    if plan.preset == "mav":
        held_out = (f"Held-out synthetic MAV sequences (generated flights of {plan.test_seconds:.0f} s that start on the "
                    f"ground, a window of real EuRoC V1_02 motion from {MAV_TEST_REPLAY_START_S:g} s; 20 Hz camera, "
                    "200 Hz IMU: EuRoC ADIS16448 noise densities plus one drawn ADIS16448-grade unit for the "
                    "platform -- initial biases, scale, misalignment, camera-IMU clock shift -- with per-sequence "
                    "turn-on repeatability and rotor vibration, results.json `imu_units`).")
    lines = [
        "# dbvio-demo report",
        "",
        f"Command: `dbvio-demo {' '.join(argv)}` at commit `{commit or 'unknown'}`.",
        f"{held_out} t_rel / r_rel: KITTI devkit "
        f"protocol over segments {', '.join(f'{x:g}' for x in plan.lengths_m)} m; ATE: RMSE, unaligned (from the "
        f"true start pose) and SE(3)-aligned (evo's --align: Umeyama rotation + translation, no scale).",
        "",
        table,
        "",
        "DB-VIO and w/o DB rows are the torch-free runtime (`dbvio_runtime.Odometer`) on the exported ONNX graphs; "
        + ("w/o DB is the single LSTM trained for as many steps on the same frozen front-end (DGF on, AGE off). "
           if "no_db" in plan.methods else "")
        + "Dead reckoning integrates the same IMU from the true initial pose and velocity.",
        "",
        "Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()),
        f"Machine: {results['environment']['cpu']} ({' '.join(results['environment']['cpu_flags'])}).",
        "",
    ]
    lines += _static_report(results)
    lines += _per_step_report(results)
    lines += _ood_report(results)
    w = results["world"]
    lines[3:3] = [f"World: `{w['name']}` (appearance {'default' if w['appearance'] == 'default' else 'wide'}, "
                    f"imaging {w['imaging']}, depth {w['depth']}, IMU unit "
                    f"{(w['imu_errors'] or {}).get('model', 'none')}; motion {w['motion']}); dataset digest "
                    f"`{w['dataset_digest'][:16]}`.", ""]
    if results.get("init_frontend"):
        lines[5:5] = [f"Stage 1 started from the trained front-end of `{results['init_frontend']['path']}` "
                      f"(sha256 `{results['init_frontend']['sha256'][:16]}`), not from random weights.", ""]
    budget = results.get("training_budget")
    if budget:
        refits = "".join(f" Before stage `{r['stage']}` ({r['elapsed_s']:.0f} s spent, {r['left_s']:.0f} s left, "
                         f"stage 1 ran at {r['speed']:.2f}x its probe's time) the stages left got "
                         f"{r['step_scale']:.2f} of their configured steps." for r in budget.get("refits", []))
        refits += "".join(f" Stage `{c['stage']}` ended after epoch {c['after_epoch'] + 1} of {c['epochs']} "
                          f"({c['elapsed_s']:.0f} s spent, {c['left_s']:.0f} s left, the later stages planned at "
                          f"{c['later_stages_planned_s']:.0f} s)." for c in budget.get("stage_cut", []))
        lines[-1:-1] = [f"Training budget: {budget['budget_s']:.0f} s; the configured steps were predicted at "
                        f"{budget['predicted_s']:.0f} s on this machine; with stage 1 planned at "
                        f"{budget.get('first_stage_margin', 1.0):.2f}x its probe's time, every stage was planned at "
                        f"{budget['step_scale']:.2f} of its steps.{refits} Steps run: {results['steps_per_stage']}."]
    unc = results.get("uncertainty")
    if unc:
        cal = unc["calibration"] or {}
        lines += [
            "## Uncertainty (DB-VIO fp32)",
            "",
            f"Average NEES per step on the held-out sequences ({unc['steps']} steps; 3 degrees of freedom each, "
            f"target {unc['target'][0]:g}-{unc['target'][1]:g}): **rotation {unc['nees_rot']:.2f}, translation "
            f"{unc['nees_trans']:.2f}** (medians {unc['nees_rot_median']:.2f}, {unc['nees_trans_median']:.2f}), "
            f"{'within' if unc['in_target'] else 'outside'} the target. The variances carry one global factor per "
            f"block calibrated on {len(cal.get('sequences', []))} training sequences ({cal.get('steps', 0)} steps): "
            f"rotation x{unc['variance_scale']['rot']:.3g}, translation x{unc['variance_scale']['trans']:.3g} "
            f"(before it, held-out NEES {unc['nees_rot_uncalibrated']:.2f} / {unc['nees_trans_uncalibrated']:.2f}).",
            "",
            "| sequence | NEES rot | NEES trans |",
            "|---|---:|---:|",
            *[f"| {k} | {v['nees_rot']:.2f} | {v['nees_trans']:.2f} |" for k, v in unc["per_sequence"].items()],
            "",
            "Health flags raised on the held-out steps: "
            + ", ".join(f"{k} {v}" for k, v in unc["status_counts"].items()) + ".",
            "",
            f"![sigma vs error]({unc['plot']})",
            "",
        ]
    for seq, files in plots.items():
        lines.append(f"## {seq}")
        lines += [f"![{Path(f).stem}]({f})" for f in files]
        lines.append("")
    (out / "report.md").write_text("\n".join(lines))


def frontend_checkpoint(path: str | Path, config_path: Path) -> dict[str, str]:
    """The checkpoint ``run_demo(init_frontend=path)`` starts stage 1 from, checked now (minutes before
    training would load it): a file, or a demo's output folder (its stage-1 checkpoint).  Its
    front-end must fit the model of ``config_path``; returns ``{"path", "sha256"}``."""
    from dbvio_train.model import DBVIO
    from dbvio_train.train.checkpoint import CheckpointError, load_frontend
    from dbvio_train.train.config import load_config

    p = Path(path)
    if p.is_dir():
        p = p / "train" / "checkpoints" / "stage_frontend.pt"
    if not p.is_file():
        raise ConfigError("init_frontend: no checkpoint file there (a demo folder must hold "
                          "train/checkpoints/stage_frontend.pt)", p)
    model = DBVIO(load_config(config_path).model_config())
    try:
        loaded = load_frontend(model, p)  # hashes the file too
    except CheckpointError as e:
        raise ConfigError(f"init_frontend: its front-end does not fit the {config_path.name} model: {e}", p) from None
    return {"path": str(p.resolve()), "sha256": loaded["sha256"]}


def run_demo(out: str | Path, quick: bool = False, seed: int = 0, progress: bool = True,
             argv: list[str] | None = None, budget_s: float | None = -1.0,
             depth_source: str | None = None, preset: str = "car", world: str = "default",
             wide_without: tuple[str, ...] = (), init_frontend: str | Path | None = None) -> dict[str, Any]:
    """Run the whole demo into ``out``; returns the content of ``results.json``.

    ``preset``: ``"car"`` (KITTI-like, the default) or ``"mav"`` (EuRoC-like, see the module docstring).

    ``depth_source``: ``"stereo"`` (train and run on stereo depth from a rendered right camera, see
    ``DemoPlan.stereo_baseline_m``) or ``"rendered"`` (exact depth, a depth sensor without noise);
    None: the preset's :data:`DEFAULT_DEPTH_SOURCE` (the wide worlds bring monocular-like depth).

    ``budget_s``: the demo's wall-clock budget (-1: the plan's; None: no budget, train every
    configured step).

    ``world``: ``"default"``, ``"wide"`` or ``"mixed"`` (:mod:`dbvio_train.demo_world`: the wider world, its
    monocular-like depth, and an out-of-distribution held-out set in results.json ``ood``);
    ``wide_without``: wide-world components left at the default world's setting
    (:data:`dbvio_train.demo_world.WIDE_COMPONENTS`), to find which one a failure comes from.

    ``init_frontend``: stage 1 starts from this checkpoint's trained front-end (a checkpoint file, or
    an earlier demo's output folder: its ``train/checkpoints/stage_frontend.pt``); checked against
    the plan's model before any data is rendered.  The wide world's curriculum: a default-world
    demo first, then ``--world wide`` from its front-end (:mod:`dbvio_train.demo_world`).
    """
    import torch

    from dbvio_runtime.trajectory_io import read_tum
    from dbvio_train.data.rig import rig_meta
    from dbvio_train.data.synthetic import write_euroc
    from dbvio_train.eval.plots import plot_error_vs_length, plot_rpe_per_axis, plot_trajectories_top_view
    from dbvio_train.eval.static import dead_reckoning_static_motion, static_motion
    from dbvio_train.eval.tables import SequenceScores, results_table_markdown
    from dbvio_train.train.checkpoint import git_commit
    from dbvio_train.train.config import load_config
    from dbvio_train.train.evaluate import evaluate_sequence
    from dbvio_train.train.loop import train
    from dbvio_export.to_onnx import export_model

    if (preset, bool(quick)) not in PLANS:
        raise ConfigError(f"preset must be 'car' or 'mav', got {preset!r}")
    plan = PLANS[(preset, bool(quick))]
    depth_source = resolve_depth_source(preset, world, depth_source, tuple(wide_without))
    plan = plan_for_depth(plan, depth_source)
    if budget_s is None or budget_s >= 0:
        from dataclasses import replace

        plan = replace(plan, budget_s=budget_s)
    from dbvio_train.demo_world import check_world, dataset_digest, world_settings

    wide_without = tuple(sorted(set(wide_without)))
    check_world(world, wide_without)
    with_ood = plan.ood_held_out > 0
    if with_ood:
        from dataclasses import replace

        plan = replace(plan, reserve_s=plan.reserve_s + plan.ood_reserve_s)
    if plan.static_held_out:
        from dataclasses import replace

        plan = replace(plan, reserve_s=plan.reserve_s + plan.static_reserve_s)
    init = None if init_frontend is None else frontend_checkpoint(init_frontend, REPO_CONFIGS / plan.config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))

    # 1. data
    train_seqs, test_seqs = make_datasets(plan, seed, progress, world, wide_without)
    ood_seqs = make_ood_sequences(plan, seed, progress, world, wide_without) if with_ood else []
    static_seqs = make_static_sequences(plan, seed, progress, world, wide_without)
    for seq in test_seqs + ood_seqs + static_seqs:  # stereo: no depth0, so dbvio-run computes depth from cam0/cam1
        write_euroc(seq, out / "data" / seq.name, depth=plan.stereo_baseline_m is None)
    world_info = {**world_settings(world, dataset_specs(plan, seed, world, wide_without), wide_without),
                  "dataset_digest": dataset_digest(train_seqs + test_seqs)}
    if world != "default":
        world_info["imaging_per_sequence"] = {s.name: s.imaging for s in test_seqs}
    timings["data"] = time.perf_counter() - t0

    # 2. training (staged)
    t = time.perf_counter()
    cfg = load_config(REPO_CONFIGS / plan.config)
    if init is not None:
        from dataclasses import replace

        cfg = replace(cfg, init_frontend=str(init["path"]))
    budget = guard = None
    if plan.budget_s is not None:
        from dbvio_train.train.budget import BudgetGuard, fit_to_budget

        left_s = plan.budget_s - (time.perf_counter() - t0) - plan.reserve_s
        configured = cfg
        cfg, budget = fit_to_budget(cfg, train_seqs, left_s)
        guard = BudgetGuard(configured, budget, started=t, planned=cfg)  # ends stage 1 early / re-fits the rest
        timings["train_probe"] = time.perf_counter() - t
        if progress:
            print(f"training budget {left_s:.0f} s: predicted {budget.predicted_s:.0f} s for the configured steps, "
                  f"step scale {budget.step_scale:.2f}")
    result = train(cfg, out / "train", train_sequences=train_seqs, progress=progress, before_stage=guard,
                   end_stage_early=guard.end_stage_early if guard is not None else None)
    cfg = result.config  # the steps the stages ran
    model = result.model.eval()
    timings["train"] = time.perf_counter() - t

    # 3. export
    t = time.perf_counter()
    commit = git_commit() or ""
    dataset = {"car": "car + KITTI 00 replay", "mav": "MAV flights + EuRoC V1_02 replay"}[plan.preset]
    meta = {"dataset": f"dbvio-demo synthetic ({dataset})", "commit": commit,
            "train_sequences": [s.name for s in train_seqs], "T_body_cam": train_seqs[0].T_bc.tolist(),
            "imu_rate_hz": float(train_seqs[0].imu_rate_hz), "checkpoint": str(result.checkpoint_path),
            # virtual camera, frame interval, depth normalisation (what the runtime matches a sequence to)
            **rig_meta(train_seqs, model.cfg.height, model.cfg.width, model.cfg.depth_normalisation)}
    if model.cfg.use_dgf:  # the training depth's provenance: dbvio-run warns when fed another source
        from dbvio_runtime.depth_provenance import common_source

        meta["depth_source"] = common_source([getattr(s, "depth_provenance", None) for s in train_seqs])
    calib = _calibration(train_seqs, model.cfg, plan.calibration_pairs)
    export_model(model, out / "model", meta=meta, int8=True, calibration=calib, decoder="dual")
    if "no_db" in plan.methods:
        export_model(model, out / "model_no_db", meta={**meta, "ablation": "no_db"}, decoder="single")
    timings["export"] = time.perf_counter() - t
    t = time.perf_counter()
    unc_calibration = _calibrate_uncertainty(out / "model", train_seqs, plan.uncertainty_calibration_sequences)
    timings["uncertainty_calibration"] = time.perf_counter() - t

    # 4. runtime (torch-free subprocesses) + 5. baseline, scored
    t = time.perf_counter()
    model_dirs = {m: d for m, d in {"dbvio_fp32": out / "model", "dbvio_int8": out / "model" / "int8",
                                    "no_db": out / "model_no_db"}.items() if m in plan.methods}
    traj_dir = out / "trajectories"
    plots_dir = out / "plots"
    scores: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in plan.methods}
    static: dict[str, dict[str, Any]] = {m: {} for m in (*plan.methods, "imu_dead_reckoning_restarted")}
    plots: dict[str, list[str]] = {}
    unc_steps: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # held-out (err, var, status) of fp32
    held_gt: dict[str, np.ndarray] = {}
    held_est: dict[str, dict[str, np.ndarray]] = {}  # method -> sequence -> poses, for the per-step diagnostic
    for seq in test_seqs:
        T_gt = seq.T_world_cam
        ests: dict[str, np.ndarray] = {}
        for method, mdir in model_dirs.items():
            tum = traj_dir / method / f"{seq.name}.runtime.tum.txt"
            tum.parent.mkdir(parents=True, exist_ok=True)
            steps_csv = tum.with_suffix("").with_suffix(".steps.csv") if method == "dbvio_fp32" else None
            run_runtime(mdir, out / "data" / seq.name, tum, steps_csv)
            data = read_tum(tum)
            if len(data.T_world_cam) != len(T_gt):
                raise TrainingError(f"{method} on {seq.name}: runtime gave {len(data.T_world_cam)} poses for "
                                   f"{len(T_gt)} frames")
            if steps_csv is not None and unc_calibration is not None:
                from dbvio_runtime.steplog import read_steps
                from dbvio_train.eval.consistency import step_errors

                st = read_steps(steps_csv)
                unc_steps[seq.name] = (step_errors(T_gt, st["outputs"][1:]), st["var"][1:], st["status"])
            ests[method] = T_gt[0] @ data.T_world_cam  # the runtime starts at identity: express in GT's world
        ests["imu_dead_reckoning"] = _dead_reckoning(seq)
        if "zero_motion" in plan.methods:  # what t_rel / ATE give an estimate that never moves (rooms bound both)
            ests["zero_motion"] = np.repeat(T_gt[:1], len(T_gt), axis=0)
        _write_trajectories(traj_dir / "ground_truth", seq.name, seq.times_s, T_gt)
        held_gt[seq.name] = T_gt
        for method, T in ests.items():
            held_est.setdefault(method, {})[seq.name] = T
            _write_trajectories(traj_dir / method, seq.name, seq.times_s, T)
            scores[method][seq.name] = evaluate_sequence(T_gt, T, plan.lengths_m)
            static[method][seq.name] = static_motion(seq.times_s, T, T_gt)
        static["imu_dead_reckoning_restarted"][seq.name] = dead_reckoning_static_motion(
            seq.imu, seq.times_s, T_gt, seq.T_bc, v_world_body_m_s=seq.trajectory.velocity_m_s(seq.times_s))
        files = [
            plot_trajectories_top_view(plots_dir / f"{seq.name}_top_view.png", T_gt,
                                       {METHOD_LABELS[m]: T for m, T in ests.items()}, title=seq.name,
                                       zoom_to_ground_truth=plan.preset == "mav"),
            plot_error_vs_length(plots_dir / f"{seq.name}_error_vs_length.png",
                                 {METHOD_LABELS[m]: scores[m][seq.name]["kitti"] for m in plan.methods},
                                 title=seq.name),
        ]
        d_gt = se3_relative(T_gt[:-1], T_gt[1:])
        d_est = se3_relative(ests["dbvio_fp32"][:-1], ests["dbvio_fp32"][1:])
        err = se3_to_rotvec_trans(se3_relative(d_gt, d_est))
        files.append(plot_rpe_per_axis(plots_dir / f"{seq.name}_rpe_per_axis.png", seq.times_s[1:], err[:, :3],
                                       err[:, 3:], title=f"{seq.name}: DB-VIO fp32 per-frame error"))
        plots[seq.name] = [str(Path(f).relative_to(out)) for f in files]
    timings["runtime_eval"] = time.perf_counter() - t
    t = time.perf_counter()
    ood = _ood_eval(out, plan, ood_seqs, scores["dbvio_fp32"], held_est["dbvio_fp32"]) if ood_seqs else None
    if ood_seqs:
        timings["ood_eval"] = time.perf_counter() - t
    t = time.perf_counter()
    static_check = run_static_check(out, plan, static_seqs) if static_seqs else None
    if static_seqs:
        timings["static_check"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0

    # 6. report
    table = results_table_markdown({
        METHOD_LABELS[m]: {s: SequenceScores(v["t_rel_pct"], v["r_rel_deg_per_km"], v["ate_rmse_m"],
                                              v["ate_se3_rmse_m"])
                           for s, v in per.items()} for m, per in scores.items()})
    results: dict[str, Any] = {"plan": asdict(plan), "commit": commit, "seed": int(seed), "timings_s": timings,
                               "depth_source": depth_source,
                               "held_out_sequences": [s.name for s in test_seqs],
                               "training_budget": {**budget.to_dict(), "refits": guard.to_dict(),
                                                   "stage_cut": guard.cuts} if budget else None,
                               "steps_per_stage": _steps_run(cfg, guard.cuts if guard is not None else []),
                               "environment": _environment(), "preset": plan.preset,
                               "imu_units": {s.name: s.imu_errors for s in test_seqs},
                               "static": _static_results(static), "world": world_info, "init_frontend": init,
                               "per_step": _per_step_results(held_gt, held_est)}
    for m, per in scores.items():
        results[m] = method_entry(per)
    if ood is not None:
        results["ood"] = ood
    if static_check is not None:
        results["static_check"] = static_check
    if plan.preset == "mav":
        results["targets"] = _mav_targets(results)
    if unc_steps:
        results["uncertainty"] = _uncertainty_results(out, unc_steps, unc_calibration)
        results["dbvio_fp32"]["nees_rot"] = results["uncertainty"]["nees_rot"]
        results["dbvio_fp32"]["nees_trans"] = results["uncertainty"]["nees_trans"]
    write_json_atomic(out / "results.json", results)
    _report(out, plan, results, table, plots, timings, commit, argv or [])
    if progress:
        print(table)
        print(f"results: {out / 'results.json'}  report: {out / 'report.md'}  ({timings['total']:.0f} s)")
    return results


def make_static_sequences(plan: DemoPlan, seed: int = 0, progress: bool = True, world: str = "default",
                          without: tuple[str, ...] = ()) -> list:
    """The standing-still check's held-out sequences (:mod:`dbvio_train.demo_static`), in ``world``,
    named ``static_test_...``."""
    from dbvio_train.demo_static import static_check_specs
    from dbvio_train.demo_world import world_specs

    specs = world_specs([("test", kw) for kw in static_check_specs(plan.preset, plan.static_held_out,
                                                                   plan.test_seconds, seed)],
                        plan.preset, world, seed, without)
    return _render_many(plan, [(f"static_test_{kw['preset']}_s{kw['seed']}", kw) for _, kw in specs],
                        "data: render static check", progress, depth=False)  # only dbvio-run reads them


def _runtime_trajectory(out: Path, method: str, seq, steps_csv: bool = False,
                        zero_velocity: bool = True) -> tuple[np.ndarray, Path | None]:
    """``dbvio-run`` of the demo's fp32 model on ``seq``'s folder: ``T_world_cam`` in the ground truth's
    world (written as TUM / KITTI under ``trajectories/<method>/``) and, with ``steps_csv``, the path
    of the run's ``--steps-out`` log (``<name>.runtime.steps.csv``)."""
    from dbvio_runtime.trajectory_io import read_tum

    tum = out / "trajectories" / method / f"{seq.name}.runtime.tum.txt"
    tum.parent.mkdir(parents=True, exist_ok=True)
    steps = tum.with_suffix("").with_suffix(".steps.csv") if steps_csv else None
    run_runtime(out / "model", out / "data" / seq.name, tum, steps, zero_velocity=zero_velocity)
    T = seq.T_world_cam[0] @ read_tum(tum).T_world_cam
    _write_trajectories(tum.parent, seq.name, seq.times_s, T)
    return T, steps


def run_static_check(out: Path, plan: DemoPlan, seqs: list) -> dict[str, Any]:
    """DB-VIO fp32 (runtime) on the static-check sequences with the zero-velocity detector (as
    shipped) and without it (the network alone), dead reckoning restarted at each static segment,
    and the detector's flags against the ground truth."""
    from dbvio_train.demo_static import detector_quality, pooled_quality, zero_velocity_flags
    from dbvio_train.eval.static import (TARGET_MEDIAN_SPEED_M_S, combine_static_motion,
                                         dead_reckoning_static_motion, static_motion)
    from dbvio_train.train.evaluate import evaluate_sequence

    runs = {"with_zero_velocity": True, "network_only": False}
    scores: dict[str, dict[str, Any]] = {k: {} for k in runs}
    static: dict[str, dict[str, Any]] = {k: {} for k in (*runs, "imu_dead_reckoning_restarted")}
    quality = {}
    for seq in seqs:
        T_gt = seq.T_world_cam
        for key, zv in runs.items():
            T, steps = _runtime_trajectory(out, f"dbvio_fp32_{key}", seq, steps_csv=True, zero_velocity=zv)
            v = evaluate_sequence(T_gt, T, plan.lengths_m)
            scores[key][seq.name] = {k: v[k] for k in SCORE_KEYS}
            static[key][seq.name] = static_motion(seq.times_s, T, T_gt)
            if zv:
                quality[seq.name] = detector_quality(seq.times_s, T_gt, zero_velocity_flags(steps))
        static["imu_dead_reckoning_restarted"][seq.name] = dead_reckoning_static_motion(
            seq.imu, seq.times_s, T_gt, seq.T_bc, v_world_body_m_s=seq.trajectory.velocity_m_s(seq.times_s))
    res: dict[str, Any] = {"sequences": [s.name for s in seqs], "target_median_m_s": TARGET_MEDIAN_SPEED_M_S}
    for key, per in static.items():
        res[key] = {"static": {**combine_static_motion(list(per.values())).summary(),
                               "per_sequence": {s: v.summary() for s, v in per.items()}}}
        if key in scores:
            res[key].update(method_entry(scores[key]))
    res["detector"] = {**pooled_quality(quality), "per_sequence": quality}
    med = res["with_zero_velocity"]["static"]["speed_median_m_s"]
    dr = res["imu_dead_reckoning_restarted"]["static"]["speed_median_m_s"]
    res["meets_target"] = None if med is None else bool(med <= TARGET_MEDIAN_SPEED_M_S and (dr is None or med <= dr))
    return res


def _ood_eval(out: Path, plan: DemoPlan, ood_seqs: list, in_dist: dict[str, dict[str, Any]],
              in_dist_est: dict[str, np.ndarray]) -> dict[str, Any]:
    """DB-VIO fp32 (runtime) on the OOD held-out set, beside its in-distribution scores on the same
    trajectories; ``transfer_gap`` = OOD minus in-distribution, per metric (averages); ``per_step_gap``
    the same for the 1-frame errors, with a block-bootstrap 95 % interval (:mod:`dbvio_train.eval.paired`:
    whether the gap is more than this run's frames could give by chance)."""
    from dbvio_train.eval.paired import per_step_transfer_gap
    from dbvio_train.eval.static import static_motion
    from dbvio_train.train.evaluate import evaluate_sequence

    per_ood: dict[str, dict[str, Any]] = {}
    per_id: dict[str, dict[str, Any]] = {}
    static = {}
    pairs = {}
    gt, est = {}, {}
    for seq in ood_seqs:
        base = seq.name.removeprefix("ood_")  # the in-distribution held-out sequence of the same trajectory
        T_gt = seq.T_world_cam
        T, _ = _runtime_trajectory(out, "dbvio_fp32_ood", seq)
        v = evaluate_sequence(T_gt, T, plan.lengths_m)
        per_ood[base] = {k: v[k] for k in SCORE_KEYS}
        per_id[base] = {k: in_dist[base][k] for k in SCORE_KEYS}
        static[seq.name] = static_motion(seq.times_s, T, T_gt)
        pairs[base] = seq.name
        gt[base], est[base] = T_gt, T

    ood_avg, id_avg = method_entry(per_ood), method_entry(per_id)
    gap = {k: None if ood_avg[k] is None or id_avg[k] is None else ood_avg[k] - id_avg[k]
           for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")}
    from dbvio_train.eval.static import combine_static_motion

    step_gap = {k: v.to_dict() for k, v in per_step_transfer_gap(gt, {b: in_dist_est[b] for b in gt}, est).items()}
    return {"sequences": pairs, "imaging": {s.name: s.imaging for s in ood_seqs},
            "dbvio_fp32": ood_avg, "dbvio_fp32_in_distribution": id_avg, "transfer_gap": gap,
            "per_step_gap": step_gap,
            "static": {**combine_static_motion(list(static.values())).summary(),
                       "per_sequence": {k: v.summary() for k, v in static.items()}}}


def _ood_report(results: dict) -> list[str]:
    """The OOD section of report.md: in-distribution vs OOD on the same trajectories, and the gap."""
    from dbvio_train.eval.tables import SequenceScores, results_table_markdown

    ood = results.get("ood")
    if not ood:
        return []

    def rows(per):
        return {s: SequenceScores(v["t_rel_pct"], v["r_rel_deg_per_km"], v["ate_rmse_m"], v["ate_se3_rmse_m"])
                for s, v in per.items()}

    table = results_table_markdown({"DB-VIO fp32 (in-distribution imaging)": rows(ood["dbvio_fp32_in_distribution"]
                                                                               ["per_sequence"]),
                                    "DB-VIO fp32 (OOD imaging)": rows(ood["dbvio_fp32"]["per_sequence"])})
    g = ood["transfer_gap"]
    return ["## Out-of-distribution imaging (transfer gap)", "",
            "The held-out trajectories below rendered again with the `ood` imaging family of "
            "`image_formation` (intrinsics, distortion, grayscale, blur, noise, JPEG outside the wide world's "
            "ranges, so outside every training sequence's; draws in results.json `ood.imaging`), run by the same "
            "DB-VIO fp32 runtime.", "",
            table, "",
            f"Transfer gap (OOD minus in-distribution, averages): **t_rel {g['t_rel_pct']:+.2f} %**, "
            f"r_rel {g['r_rel_deg_per_km']:+.1f} deg/km, ATE {g['ate_rmse_m']:+.2f} m.", "",
            *_per_step_gap_lines(ood.get("per_step_gap"))]


def _per_step_gap_lines(step: dict | None) -> list[str]:
    """The report's per-step transfer gap (absent in results written before it existed)."""
    if not step:
        return []
    from dbvio_train.eval.paired import interval_text

    t, r = step["trans_cm"], step["rot_deg"]
    verdict = lambda x: "excludes 0" if x["excludes_zero"] else "includes 0"  # noqa: E731
    return [f"Per step (1-frame RPE, the same {t['num_steps']} frames, paired): translation "
            f"{t['mean_a']:.2f} -> {t['mean_b']:.2f} cm, gap **{t['gap']:+.2f} cm** (95 % block-bootstrap interval "
            f"{interval_text(t, '+.2f')}, {verdict(t)}); "
            f"rotation {r['mean_a']:.3g} -> {r['mean_b']:.3g} deg, "
            f"gap {r['gap']:+.3g} deg ({interval_text(r, '+.3g')}, {verdict(r)}). "
            "The interval covers this model on these frames, not another training run.", ""]
