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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence as TypingSequence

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
    """Photometric jitter applied per window: gain and bias on the [0, 1] intensity scale."""

    brightness_gain: float = 0.2  # window gain in [1 - g, 1 + g]
    brightness_bias: float = 0.05  # window bias in [-b, b]
    per_frame_gain: float = 0.03  # extra per-frame exposure flicker


@dataclass
class _SeqArrays:
    rgb_u8: NDArray[np.uint8]  # (N, 3, H, W): preprocess_rgb's resized frames, exactly recoverable
    depth: NDArray[np.float32] | None  # (N, 1, H, W) normalised inverse depth
    imu: NDArray[np.float32]  # (N-1, k+1, 6)
    phi: NDArray[np.float32]  # (N-1, k+1, 3)
    rel_pose: NDArray[np.float32]  # (N-1, 6)
    T_world_cam: NDArray[np.float64]  # (N, 4, 4)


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
        self.sequences = list(sequences)
        self._arrays = [self._prepare(s) for s in self.sequences]
        self.index: list[tuple[int, int]] = []
        for si, s in enumerate(self.sequences):
            for start in range(0, len(s) - self.seq_len + 1, self.stride):
                self.index.append((si, start))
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
        if self.use_depth:
            depth = np.empty((n, 1, self.height, self.width), dtype=np.float32)
        from .rig import training_remap

        remap = training_remap(seq, self.height, self.width)  # the runtime's map into the virtual camera
        for i in range(n):
            frame = seq.load_rgb(i)
            rgb[i] = _u8_from_preprocessed(preprocess_rgb(frame if remap is None else remap.frame(frame),
                                                          self.height, self.width))
            if depth is not None:
                d = seq.load_depth(i)
                depth[i] = preprocess_depth(d if remap is None else remap.depth(d), self.height, self.width,
                                            self.depth_norm)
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
        # same float32 arithmetic as preprocess_rgb, so un-augmented items equal it bit for bit
        rgb = a.rgb_u8[s : s + L].astype(np.float32) * np.float32(RGB_SCALE) + np.float32(RGB_OFFSET)
        if self.augmentation is not None:
            rgb = self._augment(rgb)
        if a.depth is not None:
            depth = a.depth[s : s + L]
        else:
            depth = np.zeros((L, 1, self.height, self.width), dtype=np.float32)
        T = a.T_world_cam[s : s + L]
        T_start_cam = se3_inverse(T[0]) @ T
        return {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb)),
            "depth": torch.from_numpy(np.ascontiguousarray(depth)),
            "imu": torch.from_numpy(a.imu[s : s + L - 1].copy()),
            "phi": torch.from_numpy(a.phi[s : s + L - 1].copy()),
            "rel_pose": torch.from_numpy(a.rel_pose[s : s + L - 1].copy()),
            "T_start_cam": torch.from_numpy(T_start_cam.astype(np.float32)),
        }

    def _augment(self, rgb: NDArray[np.float32]) -> NDArray[np.float32]:
        aug = self.augmentation
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, ()).item()))  # per-worker torch seed
        gain = 1.0 + rng.uniform(-aug.brightness_gain, aug.brightness_gain)
        gain = gain * (1.0 + rng.uniform(-aug.per_frame_gain, aug.per_frame_gain, size=(rgb.shape[0], 1, 1, 1)))
        bias = rng.uniform(-aug.brightness_bias, aug.brightness_bias)
        x = (rgb - np.float32(RGB_OFFSET)) * gain.astype(np.float32) + np.float32(bias)
        return (np.clip(x, 0.0, 1.0) + np.float32(RGB_OFFSET)).astype(np.float32)
