"""UNet baseline (Ronneberger et al. 2015, the paper's ref. [23]) for Table 2.

The classic shape (two 3×3 conv + norm + ReLU per level, max-pool down, transposed-conv up,
concatenated skips), with a configurable base width so that it trains on a CPU in minutes.
The default (base 16, four downsamplings, ≈1.9 M parameters) is ~40× the UVM-UNet's
parameters, the same contrast the paper draws (Sec. 3.2: UNet slightly more accurate, UVM-UNet
much faster). BatchNorm is replaced by GroupNorm so that batch size 1 behaves like training.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["UNet"]


def _double_conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """UNet returning one logit per pixel; input (b, 1, H, W), H and W multiples of 2**depth.

    Args:
        in_channels: Image channels.
        num_classes: Output logit channels.
        base: Channels of the first level; level k has base · 2**k.
        depth: Number of downsamplings.
    """

    def __init__(
        self, *, in_channels: int = 1, num_classes: int = 1, base: int = 16, depth: int = 4
    ) -> None:
        super().__init__()
        widths = [base * 2**k for k in range(depth + 1)]
        self.down = nn.ModuleList()
        c_prev = in_channels
        for w in widths:
            self.down.append(_double_conv(c_prev, w))
            c_prev = w
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList()
        self.up_conv = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.up.append(nn.ConvTranspose2d(w * 2, w, 2, stride=2))
            self.up_conv.append(_double_conv(w * 2, w))
        self.final = nn.Conv2d(widths[0], num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(b, 1, H, W) images in [0, 1] → (b, 1, H, W) logits."""
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else self.pool(x))
            skips.append(x)
        skips.pop()
        for up, conv in zip(self.up, self.up_conv, strict=True):
            x = conv(torch.cat([skips.pop(), up(x)], dim=1))
        return self.final(x)
