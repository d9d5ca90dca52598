"""ResNet-18/34/50 with torchvision's parameter names, for ImageNet weights such as `resnet50-19c8e357.pth`.

Style "pytorch" (the stride sits in the 3x3 conv), as both torchvision and mmdet's `style="pytorch"` build it.
Stage outputs for an input (N, 3, H, W): layer1..4 at strides 4, 8, 16, 32 with 64/128/256/512 channels
(x4 for Bottleneck). The classifier `fc` is not built.
"""
from __future__ import annotations

import os

from typing import Dict, List, Mapping, Sequence, Tuple, Type, Union

import torch
import torch.utils.checkpoint as cp
from torch import nn

from ddeval.errors import InputError


def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs (ResNet-18/34)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module = None):
        super().__init__()
        self.conv1, self.bn1 = _conv(cin, width, 3, stride), nn.BatchNorm2d(width)
        self.conv2, self.bn2 = _conv(width, width, 3), nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 convs (ResNet-50)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module = None):
        super().__init__()
        self.conv1, self.bn1 = _conv(cin, width, 1), nn.BatchNorm2d(width)
        self.conv2, self.bn2 = _conv(width, width, 3, stride), nn.BatchNorm2d(width)
        self.conv3, self.bn3 = _conv(width, width * 4, 1), nn.BatchNorm2d(width * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


ARCHS: Dict[int, Tuple[Type[nn.Module], Tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


def freeze_norms(module: nn.Module) -> None:
    """Put every BatchNorm in `module` in eval mode (running statistics fixed; `norm_eval` while training)."""
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


class ResNet(nn.Module):
    """ResNet backbone returning the outputs of the stages in `out_indices`.

    Args:
        depth: 18, 34 or 50.
        out_indices: which of layer1..4 (0-based) to return; SparseDrive uses (0, 1, 2, 3).
        frozen_stages: -1 freezes nothing (SparseDrive); 0 freezes the stem; k >= 1 also freezes layer1..k.
            Frozen parameters get requires_grad=False and their BN layers stay in eval mode.
        norm_eval: keep every BatchNorm in eval mode during training (SparseDrive: False).
        with_cp: gradient checkpointing per residual block (saves memory, same result).
    """

    def __init__(self, depth: int = 50, out_indices: Sequence[int] = (0, 1, 2, 3), frozen_stages: int = -1,
                 norm_eval: bool = False, with_cp: bool = False):
        super().__init__()
        if depth not in ARCHS:
            raise InputError("ResNet depth", f"one of {sorted(ARCHS)}", repr(depth))
        block, counts = ARCHS[depth]
        self.out_indices, self.frozen_stages = tuple(out_indices), frozen_stages
        self.norm_eval, self.with_cp = norm_eval, with_cp
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = 64
        for i, n in enumerate(counts):
            width, stride = 64 * 2 ** i, 1 if i == 0 else 2
            down = None
            if stride != 1 or cin != width * block.expansion:
                down = nn.Sequential(_conv(cin, width * block.expansion, 1, stride),
                                     nn.BatchNorm2d(width * block.expansion))
            blocks = [block(cin, width, stride, down)]
            cin = width * block.expansion
            blocks += [block(cin, width) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_channels = [64 * 2 ** i * block.expansion for i in self.out_indices]
        for m in self.modules():  # torchvision / mmdet init; replaced when ImageNet weights are loaded
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self._freeze()

    def _frozen_modules(self) -> List[nn.Module]:
        mods: List[nn.Module] = [self.conv1, self.bn1] if self.frozen_stages >= 0 else []
        return mods + [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        self._freeze()
        if mode and self.norm_eval:
            freeze_norms(self)
        return self

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        """x (N, 3, H, W) normalised RGB -> list of (N, C_i, H / s_i, W / s_i) for i in out_indices."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(4):
            for blk in getattr(self, f"layer{i + 1}"):
                use_cp = self.with_cp and self.training and x.requires_grad
                x = cp.checkpoint(blk, x, use_reentrant=False) if use_cp else blk(x)
            if i in self.out_indices:
                outs.append(x)
        return outs


def load_torchvision_weights(model: ResNet, source: Union[str, Mapping[str, torch.Tensor]]) -> None:
    """Load a torchvision ImageNet state dict (path or mapping) into `model`, strictly except `fc.*`.

    BatchNorm `num_batches_tracked` buffers may be absent (files older than PyTorch 0.4.1, such as
    resnet50-19c8e357.pth, lack them); they are then set to 0, as torchvision does.

    Raises:
        InputError: listing the missing keys, unexpected keys and shape mismatches.
    """
    if isinstance(source, str) and not os.path.isfile(source):
        raise InputError("torchvision ResNet weights (model.pretrained)", "an existing .pth file",
                         f"no file at {source}", "download it (e.g. https://download.pytorch.org/models/"
                         "resnet50-19c8e357.pth) to that path, or train from scratch with --set model.pretrained=None")
    state = torch.load(source, map_location="cpu", weights_only=True) if isinstance(source, str) else source
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = model.state_dict()
    for k, v in own.items():
        if k.endswith("num_batches_tracked") and k not in state:
            state[k] = torch.zeros_like(v)
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: model {tuple(own[k].shape)} vs file {tuple(state[k].shape)}"
              for k in own if k in state and own[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        found = f"missing {missing[:8]}{'...' if len(missing) > 8 else ''} ({len(missing)}), " \
                f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''} ({len(unexpected)}), " \
                f"shape mismatches {shapes[:8]}"
        raise InputError("torchvision ResNet weights", "the key set and shapes of this ResNet (fc.* ignored)",
                         found, "check that the file and the configured depth are the same architecture")
    model.load_state_dict(state, strict=True)
