"""Experiment (issue 17, MAV translation): a correlation layer in front of the RGB encoder (FlowNetC-like).

    python benchmarks/mav_correlation.py OUT [--max-displacement 3] [--quick]

Why: the paper's RGB encoder is FlowNetS-style: the two frames are stacked on channels and the
convolutions must learn to compare them.  Measuring a sub-pixel translation needs products of the
two images (a correlation), which conv + BN + LeakyReLU layers with 16 channels (the small config)
approximate poorly; FlowNetC adds them explicitly.  Here each frame goes through the same two small
convolutions (3 -> 16 at full size, 16 -> 32 at half size), their local correlation over
``(2d+1)^2`` displacements at half size (d = 3: +-6 px of the input) is concatenated with the first
frame's features and projected by a 1x1 convolution to the channels of the encoder's first layer,
and the encoder's ``conv2 .. conv6`` run on that: the output map, the fusion and everything after
are unchanged.  A training-side probe (patched into ``DBVIO``, scored in torch, not exported),
run by :func:`mav_derotate.run_probe` on the default MAV demo's data, seeds and fixed steps; its
control is ``mav_derotate.py --no-warp``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mav_derotate import run_probe  # noqa: E402

from dbvio_train.model.dbvio import DBVIO  # noqa: E402
from dbvio_train.model.encoders import FLOWNET_LAYERS, FlowNetEncoder  # noqa: E402


def local_correlation(a: torch.Tensor, b: torch.Tensor, d: int) -> torch.Tensor:
    """``(B, C, H, W)`` x2 -> ``(B, (2d+1)^2, H, W)``: mean over channels of ``a(x) * b(x + delta)``."""
    h, w = a.shape[-2:]
    bp = F.pad(b, (d, d, d, d))
    return torch.stack([(a * bp[..., dy:dy + h, dx:dx + w]).mean(1)
                        for dy in range(2 * d + 1) for dx in range(2 * d + 1)], 1)


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.LeakyReLU(0.1, inplace=True))


class CorrelationEncoder(nn.Module):
    """Replaces ``FlowNetEncoder(6)``'s ``conv1`` by shared features + local correlation (module docstring)."""

    def __init__(self, base: FlowNetEncoder, d: int):
        super().__init__()
        self.base, self.d = base, int(d)
        self.features = nn.Sequential(_conv(3, 16, 1), _conv(16, 32, 2))
        c1 = base.conv1[0].out_channels
        self.project = nn.Sequential(nn.Conv2d((2 * d + 1) ** 2 + 32, c1, 1, bias=False), nn.BatchNorm2d(c1),
                                     nn.LeakyReLU(0.1, inplace=True))
        self.out_channels = base.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fa, fb = self.features(x[:, :3]), self.features(x[:, 3:])
        with torch.autocast(device_type=x.device.type, enabled=False):
            corr = local_correlation(fa.float(), fb.float(), self.d)
        y = self.project(torch.cat([corr.to(fa.dtype), fa], 1))
        for name, _, _, _ in FLOWNET_LAYERS[1:]:
            y = getattr(self.base, name)(y)
        return y


def install_correlation(d: int) -> None:
    orig_init = DBVIO.__init__

    def __init__(self, cfg):
        orig_init(self, cfg)
        self.rgb_encoder = CorrelationEncoder(self.rgb_encoder, d)

    DBVIO.__init__ = __init__


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--max-displacement", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    run_probe(Path(args.out), lambda seqs: install_correlation(args.max_displacement), args.quick,
              {"correlation_max_displacement": args.max_displacement})


if __name__ == "__main__":
    main()
