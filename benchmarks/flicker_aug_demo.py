"""Experiment (issue 17, transfer): the car demo with a wider per-frame exposure augmentation, or with the RGB
encoder standardising each frame, or matching the two frames' exposure.

    python benchmarks/flicker_aug_demo.py OUT [--frame-gain G] [--frame-norm | --gain-match] [--sensor-noise F]

Why: one factor at a time (``benchmarks/ood_factors.py``), the OOD imaging's frame-to-frame exposure
flicker -- 10-14 % per frame and an auto-exposure step in 5 % of the frames -- is what costs the car
demo model its per-step accuracy (+3.95 cm, 95 % interval +2.30 to +5.74, on a 10.8 cm mean); the
lens, grayscale, blur, noise, JPEG and rolling shutter cost nothing measurable. The default world renders
no imaging chain at all, and training augments each frame's gain by at most 3 %
(``[data] augment_frame_gain``). This runs ``dbvio-demo`` unchanged except for that one value
(``configs/demo.toml`` copied with ``augment_frame_gain`` set), under the demo's own budget; score the
result with ``benchmarks/ood_factors.py --demo OUT``. ``--frame-norm`` instead sets ``[model]
rgb_frame_norm = true`` (:func:`dbvio_train.model.encoders.standardise_frames`): the encoder cannot see an
exposure change between the frames of a pair at all, instead of learning to ignore one.  ``--gain-match`` sets
``[model] rgb_gain_match = true`` (:func:`dbvio_train.model.encoders.match_pair_gain`): the pair's two frames are
scaled to their geometric-mean intensity, which removes a gain between them without dividing by a frame's contrast.
``--sensor-noise F`` sets ``[data] augment_sensor_noise = F``: that fraction of the training windows gets the shot and
read noise of a sensor drawn from the training imaging family (:func:`dbvio_train.data.windows.apply_photometric`).
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def patched_configs(dest: Path, frame_gain: float | None = None, frame_norm: bool = False,
                    gain_match: bool = False, sensor_noise: float | None = None) -> Path:
    """A copy of ``configs/`` whose car demo config (``demo.toml``) sets ``[data] augment_frame_gain`` and / or
    ``augment_sensor_noise``, and / or ``[model] rgb_frame_norm`` or ``rgb_gain_match``."""
    from dbvio_train import demo

    shutil.copytree(demo.REPO_CONFIGS, dest)
    p = dest / "demo.toml"
    text = p.read_text()
    edits = []
    if frame_gain is not None:
        edits.append((r"(?m)^augment = true$", f"augment = true\naugment_frame_gain = {frame_gain!r}"))
    if sensor_noise is not None:
        edits.append((r"(?m)^augment = true$", f"augment = true\naugment_sensor_noise = {sensor_noise!r}"))
    if frame_norm:
        edits.append((r"(?m)^\[model\]$", "[model]\nrgb_frame_norm = true"))
    if gain_match:
        edits.append((r"(?m)^\[model\]$", "[model]\nrgb_gain_match = true"))
    for pattern, repl in edits:
        text, n = re.subn(pattern, repl, text)
        if n != 1:
            raise SystemExit(f"{p}: expected one line matching {pattern!r}, found {n}")
    p.write_text(text)
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frame-gain", type=float, default=None, help="[data] augment_frame_gain (default: the config's)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--frame-norm", action="store_true", help="[model] rgb_frame_norm = true")
    how.add_argument("--gain-match", action="store_true", help="[model] rgb_gain_match = true")
    ap.add_argument("--sensor-noise", type=float, default=None, help="[data] augment_sensor_noise (a fraction)")
    args = ap.parse_args(argv)
    from dbvio_train import demo
    from dbvio_train.demo_cli import main as demo_main

    with tempfile.TemporaryDirectory() as tmp:
        demo.REPO_CONFIGS = patched_configs(Path(tmp) / "configs", args.frame_gain, args.frame_norm,
                                            args.gain_match, args.sensor_noise)
        return demo_main(["--out", str(args.out)])


if __name__ == "__main__":
    raise SystemExit(main())
