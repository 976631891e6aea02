"""Experiment (issue 17, transfer): the car demo with a wider per-frame exposure augmentation.

    python benchmarks/flicker_aug_demo.py OUT [--frame-gain 0.15]

Why: one factor at a time (``benchmarks/ood_factors.py``), the OOD imaging's frame-to-frame exposure
flicker -- 10-14 % per frame and an auto-exposure step in 5 % of the frames -- is what costs the car
demo model its per-step accuracy (+3.95 cm, 95 % interval +2.30 to +5.74, on a 10.8 cm mean); the
lens, grayscale, blur, noise, JPEG and rolling shutter cost nothing measurable. The default world renders
no imaging chain at all, and training augments each frame's gain by at most 3 %
(``[data] augment_frame_gain``). This runs ``dbvio-demo`` unchanged except for that one value
(``configs/demo.toml`` copied with ``augment_frame_gain`` set), under the demo's own budget; score the
result with ``benchmarks/ood_factors.py --demo OUT``.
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


def patched_configs(dest: Path, frame_gain: float) -> Path:
    """A copy of ``configs/`` whose car demo config (``demo.toml``) sets ``[data] augment_frame_gain``."""
    from dbvio_train import demo

    shutil.copytree(demo.REPO_CONFIGS, dest)
    p = dest / "demo.toml"
    text, n = re.subn(r"(?m)^augment = true$", f"augment = true\naugment_frame_gain = {frame_gain!r}", p.read_text())
    if n != 1:
        raise SystemExit(f"{p}: expected one 'augment = true' line in [data], found {n}")
    p.write_text(text)
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frame-gain", type=float, default=0.15)
    args = ap.parse_args(argv)
    from dbvio_train import demo
    from dbvio_train.demo_cli import main as demo_main

    with tempfile.TemporaryDirectory() as tmp:
        demo.REPO_CONFIGS = patched_configs(Path(tmp) / "configs", args.frame_gain)
        return demo_main(["--out", str(args.out)])


if __name__ == "__main__":
    raise SystemExit(main())
