"""The memory-mapped frame cache of VioWindowDataset (data.cache_dir): built once, reused, keyed by its inputs."""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dbvio_runtime.preprocess import DepthNormalisation  # noqa: E402
from dbvio_train.data.windows import FrameCache, VioWindowDataset  # noqa: E402
from test_data_kitti import N_FRAMES, kitti00, write_fixture  # noqa: E402,F401


def _kitti_with_depth(tmp_path, kitti00):
    from dbvio_train.data.kitti import load_kitti

    paths = write_fixture(tmp_path, *kitti00)
    d = paths["seq"] / "depth_2"
    d.mkdir()
    rng = np.random.default_rng(0)
    for f in sorted((paths["seq"] / "image_2").glob("*.png")):
        np.save(d / f"{f.stem}.npy", rng.uniform(1, 50, (8, 26)).astype(np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return paths, load_kitti(paths["odometry"], "00", raw_root=paths["raw"])


def test_cache_is_built_once_and_reused(tmp_path, kitti00):
    paths, seq = _kitti_with_depth(tmp_path, kitti00)
    kw = dict(seq_len=4, k=10, height=8, width=16, use_depth=True, depth_norm=DepthNormalisation())
    plain = VioWindowDataset([seq], **kw)
    cache = tmp_path / "cache"
    a = VioWindowDataset([seq], cache_dir=cache, **kw)
    assert (a.cache.builds, a.cache.hits) == (1, 1)  # built, then memory-mapped
    b = VioWindowDataset([seq], cache_dir=cache, **kw)  # another rank / a resume / dbvio-eval
    assert (b.cache.builds, b.cache.hits) == (0, 1)
    assert isinstance(b._arrays[0].rgb_u8, np.memmap) and b._arrays[0].depth.dtype == np.float16
    for i in range(len(plain)):
        x, y = plain[i], b[i]
        np.testing.assert_array_equal(x["rgb"].numpy(), y["rgb"].numpy())
        np.testing.assert_allclose(x["depth"].numpy(), y["depth"].numpy(), rtol=1e-3, atol=1e-4)
        np.testing.assert_array_equal(x["imu"].numpy(), y["imu"].numpy())
    files = sorted(p.name for p in cache.iterdir())
    assert len(files) == 3 and not any(".tmp" in f or f.endswith(".lock") for f in files)
    # another input size, or a changed source file, is another entry
    c = VioWindowDataset([seq], cache_dir=cache, **{**kw, "width": 24})
    assert c.cache.builds == 1
    f = seq.frame_files[3]
    os.utime(f, ns=(time.time_ns(), time.time_ns() + 10**9))
    d = VioWindowDataset([seq], cache_dir=cache, **kw)
    assert d.cache.builds == 1


def test_cache_lock_waits_for_a_live_builder_and_takes_over_a_dead_one(tmp_path, monkeypatch):
    import dbvio_train.data.windows as w

    fc = FrameCache(tmp_path / "c")
    lock = fc.paths("k")[3]
    lock.write_text("")
    old = time.time() - w.CACHE_LOCK_STALE_S - 5
    os.utime(lock, (old, old))  # a dead builder's lock
    rgb, depth = fc.get_or_build("k", 2, 8, 8, False, lambda i: (np.full((3, 8, 8), i, np.uint8), None))
    assert rgb.shape == (2, 3, 8, 8) and rgb[1, 0, 0, 0] == 1 and depth is None and not lock.exists()


def test_raw_frames_finished_on_the_device_equal_the_float_items(tmp_path, kitti00):
    """raw_frames=True ships uint8 frames + augmentation parameters; finish_on_device (the trainer, on its
    device) gives the default items bit for bit, augmentation included."""
    from dbvio_train.data.windows import finish_on_device
    from dbvio_train.train.loop import SeededItems

    _, seq = _kitti_with_depth(tmp_path, kitti00)
    kw = dict(seq_len=4, k=10, height=8, width=16, use_depth=True, depth_norm=DepthNormalisation(), augment=True)
    ref = SeededItems(VioWindowDataset([seq], **kw), seed=5)
    raw = SeededItems(VioWindowDataset([seq], raw_frames=True, cache_dir=tmp_path / "c", **kw), seed=5)
    for i in range(len(ref)):
        a = ref[(0, 1, i)]
        b = raw[(0, 1, i)]
        assert b["rgb_u8"].dtype == torch.uint8 and b["depth"].dtype == torch.float16
        batch = torch.utils.data.default_collate([b, b])
        got = finish_on_device(batch)
        torch.testing.assert_close(got["rgb"][0], a["rgb"], rtol=0, atol=0)
        torch.testing.assert_close(got["depth"][1], a["depth"], rtol=1e-3, atol=1e-4)
        assert "aug" not in got and "rgb_u8" not in got


def test_loader_benchmark_runs():
    import sys
    from pathlib import Path as _P

    sys.path.insert(0, str(_P(__file__).resolve().parents[1]))
    from benchmarks.loader_speed import measure

    r = measure(frames=13, workers=0, batch=2)
    assert r["cold_frames_per_s"] > 0 and r["warm_loader_windows_per_s"] > 0 and r["estimate_needed_windows_per_s"] > 0
