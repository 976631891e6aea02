"""``dbvio-demo --world default|wide``: which synthetic world the demo trains and is held out on.

``default`` is the first demo's world (legacy materials, the pinhole training camera rendered
directly, exact rendered depth, the plan's IMU); its data stay the same: a test compares the quick
plans' :func:`world_fingerprint` with one recorded in ``tests/data``.  :func:`dataset_digest`
(SHA-256, recorded in results.json) names a run's data exactly, but only on one machine: OpenBLAS
picks its float64 kernels by CPU (SkylakeX on Intel AVX-512, Zen on AMD), and their rounding
reaches the poses, the IMU and the depth in the last bits.

``wide`` draws every sequence from the wider world of issue 17, so that the model does not learn
the clean world's shortcuts:

* appearance :meth:`~.data.synthetic.scene.Appearance.wide` (1/f textures, textureless and
  specular surfaces, random light);
* a sensor and imaging chain per sequence from the ``"train"`` family of
  :mod:`~.data.synthetic.image_formation` (intrinsics, lens distortion undistorted as at
  deployment, blur, noise, gamma, JPEG, ...);
* motion with stops: car -- every third generated drive (held-out ones too) is ``car_stops``
  (starts at rest, stops and waits); MAV -- its flights already start on the ground and hover;
* the platform's IMU unit: car -- one OXTS RT3003 unit, MAV -- one ADIS16448 unit with rotor
  vibration (as the MAV demo always has);
* the depth a device without a depth sensor has: monocular-like degraded depth
  (:data:`WIDE_DEPTH`, the study's ``mono`` row).  Stereo with the wide world is not offered: it
  was not trained or measured (``make_sequence`` can render a stereo pair through an imaging
  chain; the default world's stereo demo uses that for its OOD set).

``mixed`` is ``wide`` except that every second training sequence keeps the default world's
images (appearance and imaging chain; its motion, IMU unit and depth stay wide), so that half the
data shows motion in clean frames.  The wide-trained model memorised its 14 training sequences
(each its own camera, imaging chain and appearance) and drove the held-out ones at a speed prior,
while the default-trained model measured motion on the same wide held-out frames: ``mixed`` tests
whether clean sequences beside the wide ones teach that measurement.  Its held-out sets are the
wide world's.

``without`` (``dbvio-demo --world wide --wide-without depth imu``) leaves named components of the
wide world at their default-world setting (:data:`WIDE_COMPONENTS`), so that a failure of the wide
world can be traced to the component that causes it, one training run per component.

From random weights the wide world does not train (every configured step: 35.7 % t_rel on its
held-out set, step lengths uncorrelated with the true ones), though either its appearance or its
imaging chain alone does.  Started from a default-world demo's trained front-end
(``dbvio-demo --world wide --init-frontend DEMO_DIR``, a curriculum from clean to wide) it scores
7.9 % there and 6.2 % on the default world's held-out set (README, "A curriculum").

Beside the in-distribution held-out set, ``wide`` renders an out-of-distribution one
(:func:`ood_specs`): held-out trajectories again, with the ``"ood"`` imaging family, whose
ranges no training sequence was drawn from; the report's transfer gap is OOD minus
in-distribution on the same trajectories.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from typing import Any

import numpy as np

from dbvio_train.data.synthetic.depth_degrade import DepthDegradation
from dbvio_train.errors import ConfigError

WORLDS = ("default", "wide", "mixed")
#: what ``without`` can leave at the default world's setting
WIDE_COMPONENTS = ("appearance", "imaging", "depth", "imu", "stops")
#: the wide world's depth: what a monocular metric-depth network gives (the study's ``mono`` row)
WIDE_DEPTH = DepthDegradation(relative_scale_range=(0.8, 1.25), noise_sigma=0.10, hole_fraction=0.05,
                              hole_blob_px=2.0, max_range_m=80.0)
#: what a ``mixed`` world's clean training sequences take from the default world (how the frames look)
CLEAN_IMAGE_KEYS = ("appearance", "imaging")
#: every n-th generated car drive of a split (from the first) stops and waits in the wide world
CAR_STOPS_EVERY = 3
_PLATFORM_UNIT_SEED = 17  # + the demo seed: one IMU unit for the platform


def check_world(world: str, without: tuple[str, ...] = ()) -> None:
    if world not in WORLDS:
        raise ConfigError(f"world must be one of {WORLDS}, got {world!r}")
    bad = sorted(set(without) - set(WIDE_COMPONENTS))
    if bad:
        raise ConfigError(f"wide-world components must be among {WIDE_COMPONENTS}, got {bad}")
    if without and world == "default":
        raise ConfigError(f"'without' {tuple(without)} applies to the wide and mixed worlds only, not {world!r}")


def world_specs(specs: list[tuple[str, dict[str, Any]]], preset: str, world: str,
                seed: int = 0, without: tuple[str, ...] = ()) -> list[tuple[str, dict[str, Any]]]:
    """The demo's ``(split, make_sequence kwargs)`` in ``world`` (``default``: unchanged), the
    components in ``without`` left as in the default world (``mixed``: every second training
    sequence also without :data:`CLEAN_IMAGE_KEYS`)."""
    check_world(world, without)
    if world == "default":
        return specs
    from dbvio_train.data.synthetic import ImuErrorModel
    from dbvio_train.data.synthetic.scene import Appearance

    wide: dict[str, Any] = {"appearance": Appearance.wide(), "imaging": "train", "depth_degradation": WIDE_DEPTH}
    if preset == "car":
        wide["imu_errors"] = ImuErrorModel.oxts_rt3003().on_platform(unit_seed=seed + _PLATFORM_UNIT_SEED)
    for component, key in (("appearance", "appearance"), ("imaging", "imaging"), ("depth", "depth_degradation"),
                           ("imu", "imu_errors")):
        if component in without:
            wide.pop(key, None)
    out: list[tuple[str, dict[str, Any]]] = []
    drives = {"train": 0, "test": 0}
    train_i = 0
    for split, kw in specs:
        clean = world == "mixed" and split == "train" and train_i % 2 == 1
        train_i += split == "train"
        kw = {**kw, **{k: v for k, v in wide.items() if not (clean and k in CLEAN_IMAGE_KEYS)}}
        if kw["preset"] == "car" and "stops" not in without:
            if drives[split] % CAR_STOPS_EVERY == 0:
                kw["preset"] = "car_stops"
            drives[split] += 1
        out.append((split, kw))
    return out


def ood_specs(specs: list[tuple[str, dict[str, Any]]], n: int) -> list[dict[str, Any]]:
    """``n`` evenly picked held-out specs with the ``"ood"`` imaging family (same trajectory, scene, IMU)."""
    test = [kw for split, kw in specs if split == "test"]
    if not test or n <= 0:
        return []
    pick = sorted({int(round(x)) for x in np.linspace(0, len(test) - 1, min(n, len(test)))})
    return [{**test[i], "imaging": "ood"} for i in pick]


def world_settings(world: str, specs: list[tuple[str, dict[str, Any]]],
                   without: tuple[str, ...] = ()) -> dict[str, Any]:
    """What results.json records of the world (the per-sequence draws are in ``imaging`` / ``imu_units``)."""
    kw0 = specs[0][1]
    app = kw0.get("appearance")
    deg = kw0.get("depth_degradation")
    imu = kw0.get("imu_errors")
    motion: dict[str, dict[str, int]] = {}
    for split, kw in specs:
        motion.setdefault(split, {})
        motion[split][kw["preset"]] = motion[split].get(kw["preset"], 0) + 1
    return {
        "name": world,
        "without": sorted(without),
        "appearance": "default" if app is None else app.to_dict(),
        "imaging": kw0.get("imaging") or "none (pinhole training camera rendered directly)",
        "depth": "rendered (exact)" if deg is None else "mono-like (DepthDegradation)",
        "depth_degradation": None if deg is None else asdict(deg),
        "imu_errors": None if imu is None else {"model": imu.name, "platform_unit_seed": imu.unit_seed},
        "motion": motion,
        "clean_image_train_sequences": sum(split == "train" and "imaging" not in kw for split, kw in specs)
        if world == "mixed" else 0,
    }


def dataset_digest(seqs: list) -> str:
    """SHA-256 over every sequence's name, times, poses, IMU, frames and depth (rendered on demand).

    Bit-exact, so it differs between CPU kinds (the module docstring says why): compare data across
    machines with :func:`world_fingerprint` and :func:`fingerprint_mismatches`.
    """
    h = hashlib.sha256()
    for seq in seqs:
        h.update(seq.name.encode())
        for a in (seq.times_s, seq.T_world_cam, seq.imu):
            h.update(np.ascontiguousarray(a).tobytes())
        for i in range(len(seq.times_s)):
            h.update(np.ascontiguousarray(seq.load_rgb(i)).tobytes())
            h.update(np.ascontiguousarray(seq.load_depth(i)).tobytes())
    return h.hexdigest()


#: side of the square pixel blocks whose means stand for the frames in :func:`world_fingerprint`
FINGERPRINT_BLOCK_PX = 8

#: (relative, absolute) tolerance per fingerprint field.  Measured between OpenBLAS's SkylakeX, Zen
#: and Haswell kernels on the quick plans: poses differ by <= 2e-14, the IMU by <= 6e-12 (m/s^2, rad/s),
#: depth by <= 2e-6 m (1.2e-7 relative), frames not at all; a changed world (another texture,
#: trajectory, noise draw or IMU model) moves them by orders of magnitude more
FINGERPRINT_TOLERANCE = {"times_s": (0.0, 0.0), "T_world_cam": (1e-9, 1e-9), "imu": (1e-9, 1e-9),
                         "rgb_blocks": (0.0, 0.5), "depth_blocks": (1e-5, 1e-6)}


def _block_means(img: np.ndarray, block: int) -> np.ndarray:
    h, w = img.shape[0] // block * block, img.shape[1] // block * block
    a = np.asarray(img[:h, :w], dtype=np.float64)
    return a.reshape(h // block, block, w // block, block, *a.shape[2:]).mean(axis=(1, 3)).astype(np.float32)


def world_fingerprint(seqs: list, block: int = FINGERPRINT_BLOCK_PX) -> dict[str, np.ndarray]:
    """A compact record of synthetic data that survives another CPU's rounding.

    Why: :func:`dataset_digest` is bit-exact, and bit-exact data are a property of the machine as
    well as of the code.  This keeps times, poses and IMU whole, and the frames and depth maps as
    means over ``block``-pixel squares, so that ``fingerprint_mismatches`` can tell a changed
    world from a CPU's last-bit differences.  Keys are ``<field>/<sequence index>``.
    """
    out: dict[str, np.ndarray] = {}
    for k, seq in enumerate(seqs):
        out[f"name/{k}"] = np.array(seq.name)
        for field in ("times_s", "T_world_cam", "imu"):
            out[f"{field}/{k}"] = np.asarray(getattr(seq, field))
        n = len(seq.times_s)
        out[f"rgb_blocks/{k}"] = np.stack([_block_means(seq.load_rgb(i), block) for i in range(n)])
        out[f"depth_blocks/{k}"] = np.stack([_block_means(seq.load_depth(i), block) for i in range(n)])
    return out


def fingerprint_mismatches(reference: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> list[str]:
    """What differs between two :func:`world_fingerprint` records beyond :data:`FINGERPRINT_TOLERANCE`."""
    problems = [f"{key}: missing" for key in sorted(set(reference) - set(got))]
    problems += [f"{key}: not in the reference" for key in sorted(set(got) - set(reference))]
    for key in sorted(set(reference) & set(got)):
        ref, new = np.asarray(reference[key]), np.asarray(got[key])
        field = key.split("/")[0]
        if field == "name":
            if str(ref) != str(new):
                problems.append(f"{key}: {str(new)!r} != {str(ref)!r}")
            continue
        if ref.shape != new.shape:
            problems.append(f"{key}: shape {new.shape} != {ref.shape}")
            continue
        rtol, atol = FINGERPRINT_TOLERANCE[field]
        ref64 = ref.astype(np.float64)
        diff = np.abs(new.astype(np.float64) - ref64)
        bad = diff > atol + rtol * np.abs(ref64)
        if bad.any():
            problems.append(f"{key}: {int(bad.sum())} of {bad.size} values differ, max |diff| {diff.max():.3g} "
                            f"(tolerance rtol {rtol:g}, atol {atol:g})")
    return problems
