"""Training loader at the paper's 256x512 input from KITTI-sized PNGs: cold (frame cache being built: PNG decode,
resize, write) and warm (the cache memory-mapped), against the step rate the trainer needs.

    python benchmarks/loader_speed.py --frames 120 --workers 2 --out benchmarks/results/loader-2cpu.json

Why: a KITTI launch decoded ~16 GB of frames per rank before its first step; with the frame cache the
first run pays the decode once and every later dataset (ranks, resume, evaluation) maps it.  The
trainer's need is ``batch / step time``; the step time on a GPU is estimated from the paper model's
measured cost (15.5 GMAC per frame pair forward, ~3x for a training step) at ``--gpu-tflops``
effective -- an estimate, labelled so in the output.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

#: measured (README): the paper model's forward cost per frame pair at 256x512, multiply-accumulates
PAPER_GMAC_PER_PAIR = 15.5


def _frames(root: Path, n: int, hw: tuple[int, int] = (376, 1241)) -> tuple[list[Path], list[Path]]:
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (hw[0] // 8, hw[1] // 8, 3), np.uint8), hw[::-1])
    img_dir, dep_dir = root / "image_2", root / "depth_2"
    img_dir.mkdir(parents=True)
    dep_dir.mkdir()
    files, deps = [], []
    for i in range(n):
        f = img_dir / f"{i:06d}.png"
        cv2.imwrite(str(f), np.roll(base, 3 * i, axis=1))
        d = dep_dir / f"{i:06d}.npy"
        np.save(d, np.full(hw, 5.0 + 0.01 * i, np.float32))
        files.append(f)
        deps.append(d)
    return files, deps


def measure(frames: int = 120, workers: int = 2, batch: int = 16, seq_len: int = 11,
            gpu_tflops: float = 200.0) -> dict[str, Any]:
    import torch
    from torch.utils.data import DataLoader

    from dbvio_runtime.formats import imread_rgb, read_depth_file
    from dbvio_runtime.preprocess import DepthNormalisation
    from dbvio_train.data.sequence import Sequence
    from dbvio_train.data.windows import VioWindowDataset

    with tempfile.TemporaryDirectory() as tmp:
        files, deps = _frames(Path(tmp) / "seq", frames)
        t = np.arange(frames) * 0.1
        imu = np.c_[np.arange(-1.0, t[-1] + 1.0, 0.01), np.zeros((len(np.arange(-1.0, t[-1] + 1.0, 0.01)), 6))]
        imu[:, 6] = 9.81
        T = np.tile(np.eye(4), (frames, 1, 1))
        T[:, 2, 3] = t
        seq = Sequence("bench", t, T, imu, np.eye(4), np.diag([718.9, 718.9, 1.0]), (376, 1241),
                       lambda i: imread_rgb(files[i]), lambda i: read_depth_file(deps[i]))
        seq.frame_files, seq.depth_files = files, deps
        kw = dict(seq_len=seq_len, stride=1, k=10, height=256, width=512, use_depth=True,
                  depth_norm=DepthNormalisation(), augment=True, raw_frames=True, cache_dir=Path(tmp) / "cache")
        t0 = time.perf_counter()
        VioWindowDataset([seq], **kw)  # the first build writes the frame cache (what build_s times)
        build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = VioWindowDataset([seq], **kw)
        map_s = time.perf_counter() - t0

        def rate(ds) -> float:
            loader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, drop_last=False,
                                persistent_workers=workers > 0)
            n, t1 = 0, time.perf_counter()
            for _ in range(2):
                for b in loader:
                    n += b["rgb_u8"].shape[0]
            return n / (time.perf_counter() - t1)

        wps = rate(warm)
        step_tflop = 3 * 2 * PAPER_GMAC_PER_PAIR * 1e9 * batch * (seq_len - 1) / 1e12
        step_s = step_tflop / gpu_tflops
        return {
            "input": [256, 512], "source_png": [376, 1241], "frames": frames, "workers": workers, "batch": batch,
            "seq_len": seq_len, "torch_threads": torch.get_num_threads(),
            "cold_cache_build_s": round(build_s, 3), "cold_frames_per_s": round(frames / build_s, 1),
            "warm_cache_map_s": round(map_s, 4), "warm_loader_windows_per_s": round(wps, 1),
            "estimate_gpu_step_s": round(step_s, 4), "estimate_gpu_tflops": gpu_tflops,
            "estimate_needed_windows_per_s": round(batch / step_s, 1),
            "note": "step rate is an ESTIMATE from the measured 15.5 GMAC/pair (x3 for a training step) at the "
                    "given effective TFLOPS; loader rates are measured on this machine",
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--gpu-tflops", type=float, default=200.0, help="effective training TFLOPS assumed (estimate)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    res = measure(args.frames, args.workers, args.batch, gpu_tflops=args.gpu_tflops)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
