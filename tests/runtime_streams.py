"""Test helpers for export/runtime tests: tiny models and synthetic camera + IMU streams.

NumPy/OpenCV only at import (the torch-blocked subprocess test reads the saved streams);
the torch helpers import torch inside the functions.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

#: a tiny model so the whole export/runtime suite stays fast on two cores
TINY_CONFIG = dict(height=32, width=64, width_mult=0.125, visual_dim=32, imu_dim=32, cmf_dim=16, cmf_heads=2,
                   hidden_size=32, lstm_layers=2, imu_samples=11, dropout=0.1)
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera z forward = body x forward


@dataclass
class Stream:
    """A camera + IMU stream cut into the blocks a driver would deliver per frame."""

    frames: np.ndarray  # (N, H, W, 3) uint8 RGB
    depths: np.ndarray  # (N, H, W) float32 m
    frame_times_s: np.ndarray  # (N,)
    imu: np.ndarray  # (M, 7) the whole stream
    blocks: list[np.ndarray]  # per frame: samples since the previous block, up to the first >= frame time


def make_stream(n_frames: int = 101, hw: tuple[int, int] = (40, 72), fps: float = 20.0, imu_hz: float = 200.0,
                seed: int = 0) -> Stream:
    """Smooth textures drifting across the image, smooth depth, IMU with irregular timing."""
    import cv2

    rng = np.random.default_rng(seed)
    H, W = hw
    t0 = 100.0
    frame_t = t0 + np.arange(n_frames) / fps + rng.uniform(-2e-3, 2e-3, n_frames)
    imu_t = np.arange(t0 - 0.05, frame_t[-1] + 0.05, 1.0 / imu_hz)
    imu_t = imu_t + rng.uniform(-3e-4, 3e-4, imu_t.size)
    w = 2 * np.pi * 0.3
    gyro = np.stack([0.3 * np.sin(w * imu_t), 0.2 * np.cos(0.7 * w * imu_t), 0.4 * np.sin(1.3 * w * imu_t)], 1)
    acc = np.stack([0.5 * np.sin(w * imu_t), np.full_like(imu_t, 0.1), 9.81 + 0.3 * np.cos(w * imu_t)], 1)
    acc = acc @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T  # +g along body x ... any fixed tilt is fine
    acc = acc + rng.normal(0, 0.05, acc.shape)
    imu = np.column_stack([imu_t, gyro + rng.normal(0, 0.01, gyro.shape), acc])

    base = rng.random((H // 3 + 4, (W + 4 * n_frames) // 3 + 4, 3)).astype(np.float32)
    tex = cv2.resize(base, (W + 4 * n_frames + 8, H + 8), interpolation=cv2.INTER_CUBIC)
    tex = np.clip((tex - tex.min()) / np.ptp(tex) * 255, 0, 255).astype(np.uint8)
    dbase = cv2.resize(rng.random((5, 9)).astype(np.float32), (W + 4 * n_frames + 8, H + 8),
                       interpolation=cv2.INTER_CUBIC)
    frames = np.stack([tex[4:4 + H, 4 * i:4 * i + W] for i in range(n_frames)])
    depths = np.stack([1.0 + 15.0 * np.abs(dbase[4:4 + H, 4 * i:4 * i + W]) for i in range(n_frames)]).astype(np.float32)
    depths[:, :2, :5] = 0.0  # holes

    blocks = []
    start = 0
    for t in frame_t:
        end = int(np.searchsorted(imu_t, t, side="left")) + 1  # include the first sample >= t
        blocks.append(imu[start:end].copy())
        start = end
    return Stream(np.ascontiguousarray(frames), depths, frame_t, imu, blocks)


@contextmanager
def torch_threads(n: int = 1):
    """Run torch with ``n`` threads and restore the caller's count (the machine is shared: a
    2-thread OpenMP pool on a loaded 2-core box is ~50x slower for these tiny models)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def tiny_model(seed: int = 0, **overrides):
    """A random-init tiny DBVIO in eval mode with realistic BatchNorm statistics."""
    import torch

    from dbvio_train.model import DBVIO, ModelConfig

    torch.manual_seed(seed)
    cfg = ModelConfig(**{**TINY_CONFIG, **overrides})
    model = DBVIO(cfg)
    # calibrate BN running stats on random inputs: a fresh BN (mean 0, var 1) collapses the
    # 6 stride-2 layers to input-independent features, which would make parity tests vacuous
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = None
    model.train()
    g = torch.Generator().manual_seed(seed)
    k1 = cfg.imu_samples
    with torch.no_grad(), torch_threads(1):
        for _ in range(3):
            rgb = torch.rand(4, 3, 3, cfg.height, cfg.width, generator=g) - 0.5
            depth = torch.rand(4, 3, 1, cfg.height, cfg.width, generator=g)
            imu = torch.cat([torch.randn(4, 2, k1, 3, generator=g) * 0.3,
                             torch.randn(4, 2, k1, 3, generator=g) + torch.tensor([0.0, 0.0, 9.81])], -1)
            phi = torch.randn(4, 2, k1, 3, generator=g) * 0.5
            model(rgb, depth if cfg.use_dgf else None, imu, phi if cfg.needs_phi else None)
    return model.eval()


def reference_windows(stream: Stream, k1: int, R_world_cam0: np.ndarray, R_bc: np.ndarray):
    """The training side's inputs for the stream: IMU windows (N-1, k+1, 6) and AGE phi (N-1, k+1, 3)."""
    from dbvio_runtime.imu import AttitudeIntegrator, resample_imu

    integ = AttitudeIntegrator(R_bc, R_world_cam0)
    imu_w, phi = [], []
    for a, b in zip(stream.frame_times_s[:-1], stream.frame_times_s[1:]):
        w = resample_imu(stream.imu, a, b, k1)
        imu_w.append(w[:, 1:7])
        phi.append(integ.step(w))
    return np.array(imu_w, dtype=np.float32), np.array(phi, dtype=np.float32)


def torch_reference_poses(model, stream: Stream, R_world_cam0: np.ndarray, R_bc: np.ndarray,
                          depth_norm=None) -> np.ndarray:
    """``DBVIO.forward`` over the whole stream (batch 1): relative poses (N-1, 6) float64."""
    import torch

    from dbvio_runtime.preprocess import DepthNormalisation, preprocess_depth, preprocess_rgb

    cfg = model.cfg
    depth_norm = depth_norm or DepthNormalisation()
    rgb = np.stack([preprocess_rgb(f, cfg.height, cfg.width) for f in stream.frames])
    depth = np.stack([preprocess_depth(d, cfg.height, cfg.width, depth_norm) for d in stream.depths])
    imu_w, phi = reference_windows(stream, cfg.imu_samples, R_world_cam0, R_bc)
    with torch.no_grad(), torch_threads(1):
        poses, _ = model(torch.from_numpy(rgb)[None], torch.from_numpy(depth)[None] if cfg.use_dgf else None,
                         torch.from_numpy(imu_w)[None], torch.from_numpy(phi)[None] if cfg.needs_phi else None)
    return poses[0].double().numpy()


def run_odometer(odo, stream: Stream, R_world_cam0: np.ndarray | None = None, with_depth: bool = True):
    """Feed the stream frame by frame (``R_world_cam0``: a new stream with that AGE start, by
    ``reset``); returns the list of StepResults."""
    if R_world_cam0 is not None:
        odo.reset(R_world_cam0=R_world_cam0)
    out = []
    for i, (f, blk, t) in enumerate(zip(stream.frames, stream.blocks, stream.frame_times_s)):
        out.append(odo.step(f, blk, timestamp=float(t), depth=stream.depths[i] if with_depth else None))
    return out


_EXPORTS: dict = {}


def exported_tiny(tmp_root, name: str = "full", exporter: str = "auto", **overrides):
    """``(model, model_dir)``: a tiny model exported once per test session (cached by name)."""
    if name not in _EXPORTS:
        from dbvio_export.to_onnx import export_model

        model = tiny_model(**overrides)
        T_bc = np.eye(4)
        T_bc[:3, :3] = R_BC
        T_bc[:3, 3] = [0.1, -0.02, 0.05]
        with torch_threads(1):
            out = export_model(model, tmp_root / name, exporter=exporter,
                               meta={"dataset": "random-init (tests)", "commit": "test", "metrics": {"ate_m": None},
                                     "T_body_cam": T_bc, "imu_rate_hz": 200.0})
        _EXPORTS[name] = (model, out)
    return _EXPORTS[name]


def ns_rounded(stream: Stream) -> Stream:
    """The stream with every time rounded to whole nanoseconds (what EuRoC files store)."""
    imu = stream.imu.copy()
    imu[:, 0] = np.round(imu[:, 0] * 1e9) * 1e-9
    ft = np.round(stream.frame_times_s * 1e9) * 1e-9
    blocks, start = [], 0
    for t in ft:
        end = int(np.searchsorted(imu[:, 0], t, side="left")) + 1
        blocks.append(imu[start:end].copy())
        start = end
    return Stream(stream.frames, stream.depths, ft, imu, blocks)


def write_euroc(stream: Stream, seq_dir, with_depth: bool = True) -> None:
    """Write the stream in EuRoC layout (PNG frames, ns CSVs, depth0 as .npy metres)."""
    import cv2
    from pathlib import Path

    mav = Path(seq_dir) / "mav0"
    (mav / "cam0" / "data").mkdir(parents=True)
    (mav / "imu0").mkdir(parents=True)
    rows = []
    for f, t in zip(stream.frames, stream.frame_times_s):
        ns = int(round(t * 1e9))
        cv2.imwrite(str(mav / "cam0" / "data" / f"{ns}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        rows.append(f"{ns},{ns}.png")
    (mav / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(rows) + "\n")
    lines = [f"{int(round(r[0] * 1e9))}," + ",".join(repr(float(v)) for v in r[1:]) for r in stream.imu]
    (mav / "imu0" / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y,w_RS_S_z,a_RS_S_x [m s^-2],a_RS_S_y,a_RS_S_z\n"
        + "\n".join(lines) + "\n")
    if with_depth:
        (mav / "depth0" / "data").mkdir(parents=True)
        drows = []
        for d, t in zip(stream.depths, stream.frame_times_s):
            ns = int(round(t * 1e9))
            np.save(mav / "depth0" / "data" / f"{ns}.npy", d)
            drows.append(f"{ns},{ns}.npy")
        (mav / "depth0" / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(drows) + "\n")


def assert_same_state(a, b, where: str = "state") -> None:
    """Two odometer states (or any dataclasses of arrays, dicts and tuples) are equal, field by field,
    arrays by value: a refused step must leave every field as it was."""
    import dataclasses

    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same_state(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same_state(a[k], b[k], f"{where}[{k}]")
    elif isinstance(a, tuple) and a and isinstance(a[0], np.ndarray):
        assert len(a) == len(b), where
        for u, v in zip(a, b):
            np.testing.assert_array_equal(u, v, err_msg=where)
    elif isinstance(a, np.ndarray) or a is None:
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where
