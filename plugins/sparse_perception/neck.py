"""FPN neck (mmdet semantics) and the train-time GridMask augmentation."""
from __future__ import annotations

from typing import List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ddeval.errors import InputError


class _ConvUnit(nn.Module):
    """A conv kept under `.conv` so parameter names match mmdet's ConvModule (`lateral_convs.0.conv.weight`)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class FPN(nn.Module):
    """Feature pyramid: 1x1 laterals, top-down nearest upsampling + add, 3x3 output convs; no norm, no activation.

    Extra levels (when `num_outs` exceeds the used inputs) are stride-2 3x3 convs on the last output
    (`add_extra_convs="on_output"`), with a ReLU before every extra conv after the first. SparseDrive's setting
    (4 inputs, num_outs=4) has none.

    Args:
        in_channels: channels of the backbone outputs, e.g. [256, 512, 1024, 2048].
        out_channels: channels of every output level (256).
        num_outs: number of output levels. start_level: first backbone output used.
        relu_before_extra_convs: see above.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int = 256, num_outs: int = 4, start_level: int = 0,
                 relu_before_extra_convs: bool = True):
        super().__init__()
        used = list(in_channels)[start_level:]
        if num_outs < len(used):
            raise InputError("FPN num_outs", f">= the {len(used)} used input levels", str(num_outs))
        self.start_level, self.num_outs, self.relu_extra = start_level, num_outs, relu_before_extra_convs
        self.lateral_convs = nn.ModuleList([_ConvUnit(c, out_channels, 1) for c in used])
        self.fpn_convs = nn.ModuleList([_ConvUnit(out_channels, out_channels, 3) for _ in used])
        for _ in range(num_outs - len(used)):
            self.fpn_convs.append(_ConvUnit(out_channels, out_channels, 3, stride=2))

    def forward(self, inputs: Sequence[torch.Tensor]) -> List[torch.Tensor]:
        """inputs: backbone outputs (N, C_i, H_i, W_i), fine to coarse -> num_outs maps (N, out_channels, h, w)."""
        inputs = inputs[self.start_level:]
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[2:],
                                                              mode="nearest")
        outs = [self.fpn_convs[i](lat) for i, lat in enumerate(laterals)]
        for i in range(len(laterals), self.num_outs):
            src = outs[-1]
            outs.append(self.fpn_convs[i](F.relu(src) if self.relu_extra and i > len(laterals) else src))
        return outs


class GridMask(nn.Module):
    """GridMask as SparseDrive configures it: one mask per call for the whole batch, training only.

    With probability `prob` a grid of period d ~ randint(2, H) is drawn on a 1.5H x 1.5W canvas with random
    offsets in [0, d): stripes of width l = min(max(int(d * ratio + 0.5), 1), d - 1) along rows and columns.
    The canvas is centre-cropped to H x W. With mode=1 the (d - l)^2 squares are zeroed and the stripes kept,
    with mode=0 the stripes are zeroed. The reference's rotation draws randint(1) = 0, so it never rotates and
    none is implemented; `offset=False` in the reference, so no offset noise either.

    Random numbers come from torch's generator (`generator`, else the global one).

    Args:
        prob: probability of masking a call (0.7, never annealed). ratio: stripe ratio (0.5).
        mode: 1 keeps the stripes (SparseDrive), 0 zeroes them. use_h, use_w: draw row / column stripes.
    """

    def __init__(self, prob: float = 0.7, ratio: float = 0.5, mode: int = 1, use_h: bool = True, use_w: bool = True,
                 generator: Optional[torch.Generator] = None):
        super().__init__()
        self.prob, self.ratio, self.mode, self.use_h, self.use_w = prob, ratio, mode, use_h, use_w
        self.generator = generator

    def _randint(self, low: int, high: int) -> int:
        return int(torch.randint(low, high, (1,), generator=self.generator))

    def make_mask(self, h: int, w: int) -> torch.Tensor:
        """Draw one (h, w) float mask of 0s and 1s."""
        hh, ww = int(1.5 * h), int(1.5 * w)
        d = self._randint(2, h)
        stripe = min(max(int(d * self.ratio + 0.5), 1), d - 1)
        mask = torch.ones(hh, ww)
        st_h, st_w = self._randint(0, d), self._randint(0, d)
        if self.use_h:
            for i in range(hh // d):
                s = d * i + st_h
                mask[s:min(s + stripe, hh), :] = 0
        if self.use_w:
            for i in range(ww // d):
                s = d * i + st_w
                mask[:, s:min(s + stripe, ww)] = 0
        mask = mask[(hh - h) // 2:(hh - h) // 2 + h, (ww - w) // 2:(ww - w) // 2 + w]
        return 1 - mask if self.mode == 1 else mask

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C, H, W) normalised images -> same shape; identity in eval mode or when the draw skips."""
        if not self.training or float(torch.rand((), generator=self.generator)) > self.prob:
            return x
        return x * self.make_mask(x.shape[2], x.shape[3]).to(x)
