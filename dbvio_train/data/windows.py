"""`VioWindowDataset`: training windows of ``seq_len`` frames cut from whole sequences.

Everything expensive (image decoding + resizing with the runtime's ``preprocess_rgb`` /
``preprocess_depth``, the IMU windows, AGE over the whole sequence, labels) is computed
once per sequence in ``__init__``; ``__getitem__`` only slices arrays, so a CPU trainer
never waits on the loader.  AGE is integrated once over the whole sequence and then cut,
exactly as the streaming runtime carries the attitude -- never restarted per window.

Each item is a dict of float32 tensors (L = ``seq_len`` frames, L-1 pairs):

* ``rgb``      ``(L, 3, H, W)``  ``x / 255 - 0.5`` (``dbvio_runtime.preprocess.preprocess_rgb``)
* ``depth``    ``(L, 1, H, W)``  normalised inverse depth (``preprocess_depth``); zeros when ``use_depth=False``
* ``imu``      ``(L-1, k+1, 6)`` ``[gyro rad/s, acc m/s^2]`` per pair (time column dropped)
* ``phi``      ``(L-1, k+1, 3)`` AGE camera attitude logs
* ``rel_pose`` ``(L-1, 6)``      ``[rotvec, trans]`` of ``inv(T_{t-1}) T_t``
* ``T_start_cam`` ``(L, 4, 4)``  poses relative to the window's first frame (accumulation losses)

Frame cache (``cache_dir``, config ``data.cache_dir``): each sequence's decoded, remapped and
resized frames are written once as a uint8 ``(N, 3, H, W)`` ``.npy`` and its normalised depth as a
float16 ``(N, 1, H, W)`` ``.npy``, keyed by the source files (path, size, mtime), the input size,
the camera remap and the depth normalisation (:func:`frame_cache_key`); later datasets -- every
DDP rank, a resume, ``dbvio-eval`` -- memory-map them read-only, so the OS page cache holds one
copy for all processes instead of one decoded dataset per rank in RAM.  A lock file makes one
process build an entry while the others wait.  Cached depth is float16 (relative error <= 5e-4
on values in (0, 1]).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence as TypingSequence

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import se3_inverse
from dbvio_runtime.preprocess import DepthNormalisation, RGB_OFFSET, RGB_SCALE, preprocess_depth, preprocess_rgb

from .sequence import Sequence


@dataclass(frozen=True)
class Augmentation:
    """Photometric jitter applied per window: gain and bias on the [0, 1] intensity scale, and optionally
    sensor noise (``sensor_noise``: the fraction of windows that get it)."""

    brightness_gain: float = 0.2  # window gain in [1 - g, 1 + g]
    brightness_bias: float = 0.05  # window bias in [-b, b]
    per_frame_gain: float = 0.03  # extra per-frame exposure flicker
    #: fraction of windows whose frames get shot and read noise of a sensor drawn from the training
    #: imaging family (:meth:`~dbvio_train.data.synthetic.image_formation.ImagingConfig.train`: its gain,
    #: full well and read noise ranges), one sensor per window (:func:`apply_photometric`)
    sensor_noise: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.sensor_noise) <= 1.0:
            raise InputError(f"Augmentation.sensor_noise must be a fraction in [0, 1], got {self.sensor_noise!r}")


#: the aug vector's fields after the L per-frame gains (``raw_frames`` items): bias, output units per
#: electron (0: no noise), read noise in output units, the window's noise seed (< 2**24: exact in float32)
AUG_TAIL = 4
NOISE_SEED_LIMIT = 2**24


def apply_photometric(rgb: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor, per_e: torch.Tensor,
                      read_out: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """The training augmentation of a batch of windows, one definition for both item paths.

    ``rgb`` ``(B, L, 3, H, W)`` in ``x / 255 - 0.5``; per window ``gain`` ``(B, L)`` (per frame),
    ``bias``, ``per_e``, ``read_out``, ``seeds`` ``(B,)``.  A window with ``per_e > 0`` first gets
    sensor noise in linear light (display gamma 2.2): the variance of a linear value ``x`` is
    ``x * per_e + read_out**2`` -- :func:`~dbvio_train.data.synthetic.image_formation.sensor_noise`'s
    model, with its Poisson shot noise as a Gaussian of the same variance -- drawn from a generator
    seeded by the window's seed, so an item is augmented alike on every device and on resume.  Then
    ``clip((x + 0.5) * gain + bias, 0, 1) - 0.5``."""
    from dbvio_train.data.synthetic.image_formation import DISPLAY_GAMMA

    off = torch.tensor(RGB_OFFSET, dtype=torch.float32, device=rgb.device)
    x = rgb - off
    noisy = torch.nonzero(per_e > 0).flatten().tolist()
    if noisy:
        x = x.clone()
        for b in noisy:
            g = torch.Generator(device=rgb.device)
            g.manual_seed(int(seeds[b].item()))
            lin = torch.clamp(x[b], 0.0, 1.0) ** DISPLAY_GAMMA
            std = torch.sqrt(lin * per_e[b] + read_out[b] * read_out[b])
            lin = torch.clamp(lin + std * torch.randn(lin.shape, generator=g, device=rgb.device), 0.0, 1.0)
            x[b] = lin ** (1.0 / DISPLAY_GAMMA)
    b_ = bias.reshape(-1, 1, 1, 1, 1)
    return torch.clamp(x * gain.reshape(gain.shape[0], -1, 1, 1, 1) + b_, 0.0, 1.0) + off


@dataclass
class _SeqArrays:
    rgb_u8: NDArray[np.uint8]  # (N, 3, H, W): preprocess_rgb's resized frames, exactly recoverable
    depth: NDArray[np.floating] | None  # (N, 1, H, W) normalised inverse depth (float16 when memory-mapped)
    imu: NDArray[np.float32]  # (N-1, k+1, 6)
    phi: NDArray[np.float32]  # (N-1, k+1, 3)
    rel_pose: NDArray[np.float32]  # (N-1, 6)
    T_world_cam: NDArray[np.float64]  # (N, 4, 4)


#: bump when the cached arrays' meaning changes (preprocessing, layout)
CACHE_VERSION = 1
#: a cache lock not touched for this long (s) belongs to a dead process and is taken over
CACHE_LOCK_STALE_S = 300.0


def _stat(p: Any) -> list:
    st = Path(p).stat()
    return [str(Path(p).resolve()), int(st.st_size), int(st.st_mtime_ns)]


def frame_cache_key(seq: Sequence, height: int, width: int, depth_norm: DepthNormalisation | None,
                    remap: Any) -> str | None:
    """The cache key of a sequence's prepared frames, or None when it has no source files to key on."""
    files = getattr(seq, "frame_files", None)
    if not files:
        return None
    dfiles = getattr(seq, "depth_files", None) if depth_norm is not None else None
    if depth_norm is not None and not dfiles:
        return None
    doc = {"v": CACHE_VERSION, "frames": [_stat(p) for p in files],
           "depth": [_stat(p) for p in dfiles] if dfiles else None, "size": [int(height), int(width)],
           "rgb": "preprocess_rgb(INTER_AREA) as uint8",
           "remap": None if remap is None else [remap.source.to_dict(), remap.output.to_dict()],
           "depth_norm": None if depth_norm is None else [depth_norm.min_depth_m, depth_norm.max_depth_m]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:32]


class FrameCache:
    """Memory-mapped prepared frames on disk (see the module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits = self.builds = 0

    def paths(self, key: str) -> tuple[Path, Path, Path, Path]:
        return (self.root / f"{key}.rgb.npy", self.root / f"{key}.depth.npy", self.root / f"{key}.json",
                self.root / f"{key}.lock")

    def load(self, key: str) -> tuple[NDArray[np.uint8], NDArray[np.float16] | None] | None:
        rgb_p, dep_p, meta_p, _ = self.paths(key)
        if not meta_p.is_file():
            return None
        meta = json.loads(meta_p.read_text())
        rgb = np.load(rgb_p, mmap_mode="r")
        depth = np.load(dep_p, mmap_mode="r") if meta.get("depth") else None
        self.hits += 1
        return rgb, depth

    def get_or_build(self, key: str, n: int, height: int, width: int, with_depth: bool,
                     fill: Any, name: str = "") -> tuple[NDArray[np.uint8], NDArray[np.float16] | None]:
        """The entry ``key``; built with ``fill(i) -> (rgb_u8 (3,H,W), depth (1,H,W) | None)`` if absent."""
        rgb_p, dep_p, meta_p, lock_p = self.paths(key)
        while True:
            got = self.load(key)
            if got is not None:
                return got
            try:
                fd = os.open(lock_p, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:  # another process builds it: wait, or take over a dead one's lock
                try:
                    if time.time() - lock_p.stat().st_mtime > CACHE_LOCK_STALE_S:
                        lock_p.unlink(missing_ok=True)
                except FileNotFoundError:
                    pass
                time.sleep(0.2)
                continue
            os.close(fd)
            try:
                return self._build(key, n, height, width, with_depth, fill, name)
            finally:
                lock_p.unlink(missing_ok=True)

    def _build(self, key, n, height, width, with_depth, fill, name):
        from numpy.lib.format import open_memmap

        rgb_p, dep_p, meta_p, lock_p = self.paths(key)
        tag = f".tmp-{os.getpid()}"
        rgb_t, dep_t = rgb_p.with_name(rgb_p.name + tag), dep_p.with_name(dep_p.name + tag)
        rgb = open_memmap(rgb_t, mode="w+", dtype=np.uint8, shape=(n, 3, height, width))
        dep = open_memmap(dep_t, mode="w+", dtype=np.float16, shape=(n, 1, height, width)) if with_depth else None
        for i in range(n):
            r, d = fill(i)
            rgb[i] = r
            if dep is not None:
                dep[i] = d
            if i % 64 == 0:
                os.utime(lock_p)  # alive
        rgb.flush()
        del rgb
        os.replace(rgb_t, rgb_p)
        if dep is not None:
            dep.flush()
            del dep
            os.replace(dep_t, dep_p)
        tmp = meta_p.with_name(meta_p.name + tag)
        tmp.write_text(json.dumps({"name": name, "frames": n, "size": [height, width], "depth": with_depth,
                                   "version": CACHE_VERSION}))
        os.replace(tmp, meta_p)  # last: the entry is complete
        self.builds += 1
        return self.load(key)


def window_starts(n_frames: int, seq_len: int, stride: int) -> range:
    """First frames of the windows a sequence of ``n_frames`` holds: the dataset's index, and what a
    planner counts to know how many batches one pass over the data is (the study's epoch capacity)."""
    return range(0, int(n_frames) - int(seq_len) + 1, int(stride))


def _u8_from_preprocessed(x: NDArray[np.float32]) -> NDArray[np.uint8]:
    """Invert ``preprocess_rgb``'s affine map exactly (its input was uint8) to store 4x smaller."""
    return np.rint((x - np.float32(RGB_OFFSET)) / np.float32(RGB_SCALE)).astype(np.uint8)


class VioWindowDataset(Dataset):
    """Windows of ``seq_len`` frames, every ``stride`` frames, over a list of :class:`Sequence`.

    ``stride`` defaults to ``seq_len - 1`` (consecutive windows share one frame, so every
    pair is seen once an epoch).  ``height``/``width`` is the network input size.
    """

    def __init__(
        self,
        sequences: TypingSequence[Sequence],
        seq_len: int = 11,
        stride: int | None = None,
        k: int = 10,
        height: int = 64,
        width: int = 128,
        use_depth: bool = True,
        augment: bool | Augmentation = False,
        depth_norm: DepthNormalisation | None = None,
        seed: int = 0,
        cache_dir: str | Path | None = None,
        raw_frames: bool = False,
    ):
        if seq_len < 2:
            raise InputError(f"seq_len must be >= 2 frames, got {seq_len}")
        self.seq_len = int(seq_len)
        self.stride = int(stride) if stride is not None else max(self.seq_len - 1, 1)
        if self.stride < 1:
            raise InputError(f"stride must be >= 1, got {self.stride}")
        self.k = int(k)
        self.height, self.width = int(height), int(width)
        self.use_depth = bool(use_depth)
        self.depth_norm = depth_norm
        self.augmentation = Augmentation() if augment is True else (augment or None)
        self._rng = np.random.default_rng(seed)
        self.cache = FrameCache(cache_dir) if cache_dir is not None else None
        #: items carry ``rgb_u8`` (uint8) + ``aug`` parameters instead of float ``rgb``; the trainer finishes
        #: them on its device (:func:`finish_on_device`): 4x less to copy, normalisation on the GPU
        self.raw_frames = bool(raw_frames)
        self.sequences = list(sequences)
        # ranks prepare the sequences in rotated orders: with a frame cache each builds a different one first
        # (per-sequence locks), so N ranks decode N sequences at once instead of queueing on the first
        rank = int(os.environ.get("RANK", "0")) if self.cache is not None else 0
        order = [(i + rank) % len(self.sequences) for i in range(len(self.sequences))] if self.sequences else []
        arrays: dict[int, _SeqArrays] = {i: self._prepare(self.sequences[i]) for i in order}
        self._arrays = [arrays[i] for i in range(len(self.sequences))]
        self.index: list[tuple[int, int]] = [(si, start) for si, s in enumerate(self.sequences)
                                             for start in window_starts(len(s), self.seq_len, self.stride)]
        if not self.index:
            raise InputError(f"no sequence has {self.seq_len} frames; lengths {[len(s) for s in self.sequences]}")

    def _prepare(self, seq: Sequence) -> _SeqArrays:
        n = len(seq)
        rgb = np.empty((n, 3, self.height, self.width), dtype=np.uint8)
        depth = None
        if self.use_depth and not seq.has_depth:
            raise InputError(
                f"sequence {seq.name!r} has no depth but use_depth=True (a DGF model would train on zeros): "
                "provide depth maps (EuRoC mav0/depth0, KITTI sequences/XX/depth_2) or use use_dgf=false"
            )
        if self.use_depth and not isinstance(self.depth_norm, DepthNormalisation):
            raise InputError("use_depth=True needs depth_norm: the model's DepthNormalisation "
                             "(ModelConfig.depth_normalisation), so training normalises depth as its export will")
        from .rig import training_remap

        remap = training_remap(seq, self.height, self.width)  # the runtime's map into the virtual camera

        def fill(i: int) -> tuple[NDArray[np.uint8], NDArray[np.float32] | None]:
            frame = seq.load_rgb(i)
            r = _u8_from_preprocessed(preprocess_rgb(frame if remap is None else remap.frame(frame),
                                                     self.height, self.width))
            if not self.use_depth:
                return r, None
            d = seq.load_depth(i)
            return r, preprocess_depth(d if remap is None else remap.depth(d), self.height, self.width,
                                       self.depth_norm)

        key = None if self.cache is None else frame_cache_key(
            seq, self.height, self.width, self.depth_norm if self.use_depth else None, remap)
        if key is not None:
            rgb, depth = self.cache.get_or_build(key, n, self.height, self.width, self.use_depth, fill, seq.name)
        else:
            if self.use_depth:
                depth = np.empty((n, 1, self.height, self.width), dtype=np.float32)
            for i in range(n):
                rgb[i], d = fill(i)
                if depth is not None:
                    depth[i] = d
        wins = seq.imu_windows(self.k)
        return _SeqArrays(
            rgb_u8=rgb,
            depth=depth,
            imu=wins[:, :, 1:7].astype(np.float32),
            phi=seq.age_phi(self.k).astype(np.float32),
            rel_pose=seq.relative_pose_labels().astype(np.float32),
            T_world_cam=seq.T_world_cam,
        )

    def __len__(self) -> int:
        return len(self.index)

    def window_info(self, idx: int) -> tuple[str, int]:
        """(sequence name, first frame index) of item ``idx``."""
        si, start = self.index[idx]
        return self.sequences[si].name, start

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        si, s = self.index[idx]
        a = self._arrays[si]
        L = self.seq_len
        out: dict[str, torch.Tensor] = {}
        if self.raw_frames:
            out["rgb_u8"] = torch.from_numpy(np.array(a.rgb_u8[s : s + L]))  # a private copy of the window
            if self.augmentation is not None:
                out["aug"] = torch.from_numpy(self._augment_params(L))
        else:
            # same float32 arithmetic as preprocess_rgb, so un-augmented items equal it bit for bit
            rgb = a.rgb_u8[s : s + L].astype(np.float32) * np.float32(RGB_SCALE) + np.float32(RGB_OFFSET)
            if self.augmentation is not None:
                rgb = self._augment(rgb)
            out["rgb"] = torch.from_numpy(np.ascontiguousarray(rgb))
        if a.depth is not None:
            depth = a.depth[s : s + L]
            depth = np.array(depth) if self.raw_frames else depth.astype(np.float32)
        else:
            depth = np.zeros((L, 1, self.height, self.width), dtype=np.float32)
        T = a.T_world_cam[s : s + L]
        T_start_cam = se3_inverse(T[0]) @ T
        return {
            **out,
            "depth": torch.from_numpy(np.ascontiguousarray(depth)),
            "imu": torch.from_numpy(a.imu[s : s + L - 1].copy()),
            "phi": torch.from_numpy(a.phi[s : s + L - 1].copy()),
            "rel_pose": torch.from_numpy(a.rel_pose[s : s + L - 1].copy()),
            "T_start_cam": torch.from_numpy(T_start_cam.astype(np.float32)),
        }

    def _augment_params(self, n: int) -> NDArray[np.float32]:
        """The window's aug vector, from the item's (seeded) torch RNG: ``n`` per-frame gains, then
        :data:`AUG_TAIL` fields (bias, per_e, read_out, noise seed; :func:`apply_photometric`)."""
        aug = self.augmentation
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, ()).item()))  # per-worker torch seed
        gain = 1.0 + rng.uniform(-aug.brightness_gain, aug.brightness_gain)
        gain = gain * (1.0 + rng.uniform(-aug.per_frame_gain, aug.per_frame_gain, size=n))
        bias = rng.uniform(-aug.brightness_bias, aug.brightness_bias)
        per_e = read_out = 0.0
        seed = 0
        if aug.sensor_noise > 0 and rng.uniform() < aug.sensor_noise:
            from dbvio_train.data.synthetic.image_formation import ImagingConfig

            c = ImagingConfig.train()
            per_e = rng.uniform(*c.gain) / rng.uniform(*c.full_well_e)  # output units per electron
            read_out = rng.uniform(*c.read_noise_e) * per_e
            seed = int(rng.integers(0, NOISE_SEED_LIMIT))
        return np.r_[gain, bias, per_e, read_out, seed].astype(np.float32)

    def _augment(self, rgb: NDArray[np.float32]) -> NDArray[np.float32]:
        v = torch.from_numpy(self._augment_params(rgb.shape[0]))[None]
        out = apply_photometric(torch.from_numpy(rgb)[None], *unpack_aug(v, rgb.shape[0]))
        return out[0].numpy()


def unpack_aug(aug: torch.Tensor, L: int) -> tuple[torch.Tensor, ...]:
    """A batch of aug vectors ``(B, L + AUG_TAIL)`` -> :func:`apply_photometric`'s gain, bias, per_e,
    read_out, seeds."""
    if aug.shape[-1] != L + AUG_TAIL:
        raise InputError(f"aug vectors of {L} frames must have {L + AUG_TAIL} values, got {aug.shape[-1]}")
    return aug[:, :L], aug[:, L], aug[:, L + 1], aug[:, L + 2], aug[:, L + 3]


def finish_on_device(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A batch of ``raw_frames`` items, already on the training device -> the float items of the default mode.

    The same float32 arithmetic as ``preprocess_rgb`` and ``VioWindowDataset._augment`` (uint8 x 1/255 - 0.5,
    then :func:`apply_photometric`), so a CPU run gives the default mode's batch bit for bit; on a GPU the
    normalisation and augmentation run there.  Depth (float16 from the cache) -> float32.
    """
    if "rgb_u8" not in batch:
        return batch
    out = dict(batch)
    u8 = out.pop("rgb_u8")
    rgb = u8.to(torch.float32) * torch.tensor(RGB_SCALE, dtype=torch.float32, device=u8.device) \
        + torch.tensor(RGB_OFFSET, dtype=torch.float32, device=u8.device)
    aug = out.pop("aug", None)
    if aug is not None:
        rgb = apply_photometric(rgb, *unpack_aug(aug, rgb.shape[1]))
    out["rgb"] = rgb
    out["depth"] = out["depth"].to(torch.float32)
    return out
