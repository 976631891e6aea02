"""FlowNetS-style convolutional encoders for the RGB pair (6 channels) and the depth pair (2).

The layer list is FlowNetS's contracting part as the learned-VIO baselines use it (VS-VIO,
SS-VIO): ``conv1 k7s2 64, conv2 k5s2 128, conv3 k5s2 256, conv3_1 k3 256, conv4 k3s2 512,
conv4_1 512, conv5 k3s2 512, conv5_1 512, conv6 k3s2 1024``, each ``Conv(bias=False) ->
BatchNorm -> LeakyReLU(0.1)``.  Each layer is an ``nn.Sequential`` named like the public
FlowNetS-BN checkpoint (``conv1.0.weight``, ``conv1.1.running_mean`` ...), so its weights
load by name.  The encoder returns the feature **map** (stride 64); flattening happens in
:class:`~dbvio_train.model.visual_fusion.VisualFusion`.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from dbvio_runtime.errors import InputError
from dbvio_runtime.preprocess import RGB_OFFSET

#: (name, out channels at width_mult 1, kernel, stride)
FLOWNET_LAYERS: tuple[tuple[str, int, int, int], ...] = (
    ("conv1", 64, 7, 2),
    ("conv2", 128, 5, 2),
    ("conv3", 256, 5, 2),
    ("conv3_1", 256, 3, 1),
    ("conv4", 512, 3, 2),
    ("conv4_1", 512, 3, 1),
    ("conv5", 512, 3, 2),
    ("conv5_1", 512, 3, 1),
    ("conv6", 1024, 3, 2),
)


def scaled_channels(channels: int, width_mult: float) -> int:
    """Channel count times ``width_mult``, at least 4."""
    return max(4, int(round(channels * float(width_mult))))


def _conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel_size=kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.LeakyReLU(0.1, inplace=True),
    )


#: the spread each frame is standardised to (``frame_norm``): about a natural image's in ``x / 255 - 0.5``
FRAME_NORM_STD = 0.25
FRAME_NORM_EPS = 1e-6


def standardise_frames(x: Tensor, frames: int) -> Tensor:
    """``(B, frames * c, H, W)``: each frame's ``c`` channels to zero mean and :data:`FRAME_NORM_STD` spread.

    Why: a frame-to-frame exposure change (auto-exposure, flicker) is an affine change of a frame's
    values; standardised, the pair the convolutions see no longer differs by it.  A constant frame
    (zero spread) stays at zero (``FRAME_NORM_EPS``)."""
    y = x.unflatten(1, (frames, x.shape[1] // frames))
    mean = y.mean(dim=(2, 3, 4), keepdim=True)
    centred = y - mean
    var = (centred * centred).mean(dim=(2, 3, 4), keepdim=True)
    return (centred * torch.rsqrt(var + FRAME_NORM_EPS) * FRAME_NORM_STD).flatten(1, 2)


#: the darkest frame mean (on the ``[0, 1]`` intensity scale) :func:`match_pair_gain` divides by
GAIN_MATCH_EPS = 1e-3


def match_pair_gain(x: Tensor, frames: int = 2) -> Tensor:
    """``(B, frames * c, H, W)`` in the encoder's ``x / 255 - 0.5`` scale: each frame's intensities
    scaled so that every frame of the pair has the pair's geometric-mean intensity.

    Why: an exposure or gain change between two frames (auto-exposure, mains flicker) multiplies a
    frame's display values by one factor -- exactly so for a gain ``b`` on linear light under the
    sensor's power-law transfer curve, ``(b L) ** (1 / gamma) = b ** (1 / gamma) L ** (1 / gamma)``,
    up to clipping.  The pair the convolutions see then no longer differs by it; the same gain on
    both frames (the scene's light level) is left as it was.  Unlike :func:`standardise_frames`
    (zero mean, a fixed spread), nothing is divided by a frame's contrast: the factors are about 1,
    so a low-contrast frame's sensor noise is not amplified.  This is the gain half of the affine
    brightness compensation direct odometry estimates per frame pair (Engel et al., DSO), here in
    closed form from the frames' means."""
    y = x.unflatten(1, (frames, x.shape[1] // frames)) - RGB_OFFSET  # [0, 1] intensities
    mean = y.mean(dim=(2, 3, 4), keepdim=True).clamp_min(GAIN_MATCH_EPS)
    log_mean = torch.log(mean)
    scale = torch.exp(log_mean.mean(dim=1, keepdim=True) - log_mean)
    return (y * scale + RGB_OFFSET).flatten(1, 2)


class FlowNetEncoder(nn.Module):
    """FlowNetS contracting encoder on a channel-stacked frame pair; returns the stride-64 map.

    ``frame_norm``: standardise each of the pair's two frames first (:func:`standardise_frames`);
    ``gain_match``: equalise the two frames' exposure first (:func:`match_pair_gain`).  At most one."""

    def __init__(self, in_ch: int, width_mult: float = 1.0, frame_norm: bool = False, gain_match: bool = False):
        super().__init__()
        if in_ch < 1:
            raise InputError(f"FlowNetEncoder: in_ch must be >= 1, got {in_ch}")
        for name, on in (("frame_norm", frame_norm), ("gain_match", gain_match)):
            if on and in_ch % 2:
                raise InputError(f"FlowNetEncoder: {name} needs a pair (an even in_ch), got {in_ch}")
        if frame_norm and gain_match:
            raise InputError("FlowNetEncoder: frame_norm and gain_match are alternatives; choose one")
        self.in_ch = int(in_ch)
        self.width_mult = float(width_mult)
        self.frame_norm = bool(frame_norm)
        self.gain_match = bool(gain_match)
        prev = self.in_ch
        for name, ch, k, s in FLOWNET_LAYERS:
            out = scaled_channels(ch, width_mult)
            self.add_module(name, _conv_bn(prev, out, k, s))
            prev = out
        self.out_channels = prev

    @staticmethod
    def output_hw(height: int, width: int) -> tuple[int, int]:
        """Spatial size of the output map for an ``height x width`` input."""
        h, w = height, width
        for _, _, k, s in FLOWNET_LAYERS:
            p = (k - 1) // 2
            h = (h + 2 * p - k) // s + 1
            w = (w + 2 * p - k) // s + 1
        return h, w

    def forward(self, x: Tensor) -> Tensor:
        """``(B, in_ch, H, W) -> (B, C6, H/64, W/64)`` (rounded up)."""
        if self.frame_norm:
            x = standardise_frames(x, 2)
        elif self.gain_match:
            x = match_pair_gain(x, 2)
        for name, _, _, _ in FLOWNET_LAYERS:
            x = getattr(self, name)(x)
        return x


def load_flownet_state_dict(
    encoder: FlowNetEncoder, state_dict: Mapping[str, Tensor], adapt_first_layer: bool = True
) -> list[str]:
    """Load FlowNetS-BN checkpoint weights (``conv1.0.weight``, ``conv1.1.*`` ... ``conv6.*``).

    Accepts the raw state dict, a checkpoint dict with a ``"state_dict"`` entry, and
    ``module.``-prefixed keys (DataParallel).  Keys of other layers (``deconv*``,
    ``predict_flow*``, ``conv6_1``) are ignored.  When the encoder's first layer has a
    different input channel count (the 2-channel depth encoder), ``adapt_first_layer``
    averages each frame's 3 RGB input filters into one (frame 1 -> channel 0, frame 2 ->
    channel 1); otherwise that key is skipped.

    Returns the list of encoder keys that were loaded.  Raises :class:`InputError` on a
    shape mismatch (e.g. an encoder with ``width_mult != 1``) or when nothing matched.
    """
    if "state_dict" in state_dict and isinstance(state_dict["state_dict"], Mapping):
        state_dict = state_dict["state_dict"]
    src = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}
    own = encoder.state_dict()
    new: dict[str, Tensor] = {}
    for key, target in own.items():
        if key not in src:
            continue
        value = torch.as_tensor(src[key])
        if key == "conv1.0.weight" and value.shape != target.shape:
            if (
                adapt_first_layer
                and value.ndim == 4
                and value.shape[1] == 6
                and target.shape[1] == 2
                and value.shape[0] == target.shape[0]
                and value.shape[2:] == target.shape[2:]
            ):
                value = torch.stack([value[:, :3].mean(1), value[:, 3:].mean(1)], 1)
            else:
                continue
        if value.shape != target.shape:
            raise InputError(
                f"load_flownet_state_dict: {key} has shape {tuple(value.shape)} in the checkpoint but "
                f"{tuple(target.shape)} in the encoder (FlowNetS weights need width_mult=1.0)"
            )
        new[key] = value.to(target.dtype)
    if not new:
        raise InputError("load_flownet_state_dict: no FlowNetS-BN keys (conv1.0.weight ...) in the state dict")
    own.update(new)
    encoder.load_state_dict(own)
    return sorted(new)
