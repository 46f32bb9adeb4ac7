"""ResNet-18-style BEV decoders with three heads (segmentation, instance embedding, direction).

:class:`ReferenceDecoder` is HDMapNet's / P-MapNet's ``BevEncode``: a new 7×7 stride-2 stem (C_in → w) + BN +
ReLU, no max-pool, ResNet-18 ``layer1``-``layer3`` (w, 2w, 4w at H/2, H/4, H/8; random init,
zero-init residual), then THREE SEPARATE decoders, one per head, each ``Up`` (layer3 ×4 bilinear, concat
layer1, two 3×3 convs to 4w) and ×2 bilinear → 3×3 4w → 2w → 1×1 to the head. With w = 64 and C_in = 192
it has P-MapNet's 8,252,729 parameters.

:class:`FastDecoder` keeps the inputs and outputs and the ResNet trunk but is built for speed (the
profile of the reference shows the three full-resolution head decoders cost ~70 % of the post-BEV time):
a 3×3 stride-2 stem instead of 7×7; ONE shared decoder instead of three: layer3 reduced by a 1×1 conv
to 2w before it is upsampled (FPN-style lateral), concatenated with layer1, 3×3 convs 3w → 2w → w at
H/2 (the reference: 5w → 4w → 4w per head), ×2 bilinear, one 3×3 conv w → w at full resolution (the
reference: 4w → 2w per head), then the three 1×1 heads on the same features (converted once to NCHW
so that the outputs come out contiguous).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """Conv (no bias) + BatchNorm + ReLU, 'same' padding for odd kernels."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class StridedPointwiseConv(nn.Conv2d):
    """A 1×1 convolution with stride s computed as ``x[..., ::s, ::s]`` then a stride-1 1×1 convolution.

    The same function, parameters and state-dict keys as ``nn.Conv2d(c_in, c_out, 1, s, bias=False)``. Why not
    that module: on torch 2.13's CPU (oneDNN) its backward with channels-last tensors and 2 <= c_in < 16 input
    channels corrupts the heap (``double free or corruption``; measured at 100 × 200 px), which is exactly the
    ResNet projection of a narrow decoder (width 8 or 12) in the fast variant. Subsampling first also skips
    the 3/4 of the products that the stride throws away.
    """

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__(c_in, c_out, 1, stride, 0, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        s = self.stride
        return F.conv2d(x[..., :: s[0], :: s[1]], self.weight)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3×3 convs), 1×1 projection when the shape changes; zero-init last BN."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(StridedPointwiseConv(c_in, c_out, stride), nn.BatchNorm2d(c_out))
        for conv in (self.conv1, self.conv2):
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        nn.init.zeros_(self.bn2.weight)  # zero_init_residual, as torchvision's resnet18(zero_init_residual=True)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def make_stage(c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
    """``blocks`` basic blocks, the first one strided."""
    layers = [BasicBlock(c_in, c_out, stride)] + [BasicBlock(c_out, c_out) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def resize_to(x: Tensor, size: Sequence[int]) -> Tensor:
    """Bilinear resize (align_corners=True, as HDMapNet) to ``size`` = (h, w); identity when equal."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


class Up(nn.Module):
    """Upsample the deep map to the skip's size, concatenate [skip, deep], two 3×3 conv-BN-ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(conv_bn_relu(c_in, c_out), conv_bn_relu(c_out, c_out))

    def forward(self, deep: Tensor, skip: Tensor) -> Tensor:
        return self.conv(torch.cat([skip, resize_to(deep, skip.shape[-2:])], dim=1))


class Trunk(nn.Module):
    """ResNet-18 layer1-3 (w, 2w, 4w; strides 1, 2, 2) after a stem; returns (layer1, layer3) features."""

    def __init__(self, width: int, blocks: int) -> None:
        super().__init__()
        self.layer1 = make_stage(width, width, blocks, 1)
        self.layer2 = make_stage(width, 2 * width, blocks, 2)
        self.layer3 = make_stage(2 * width, 4 * width, blocks, 2)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x1 = self.layer1(x)
        return x1, self.layer3(self.layer2(x1))


class ReferenceHead(nn.Module):
    """One of BevEncode's three decoders: Up(w + 4w → 4w), ×2 bilinear, 3×3 4w → 2w + BN + ReLU, 1×1 → out."""

    def __init__(self, width: int, c_out: int) -> None:
        super().__init__()
        self.up1 = Up(5 * width, 4 * width)
        self.conv = conv_bn_relu(4 * width, 2 * width)
        self.out = nn.Conv2d(2 * width, c_out, 1)

    def forward(self, x1: Tensor, x3: Tensor, size: Sequence[int]) -> Tensor:
        x = self.up1(x3, x1)
        return self.out(self.conv(resize_to(x, size)))


class ReferenceDecoder(nn.Module):
    """P-MapNet's ``BevEncode`` (see the module docstring): (B, C_in, H, W) → one (B, c, H, W) map per head."""

    def __init__(self, c_in: int, width: int, blocks: int, head_channels: Sequence[int]) -> None:
        super().__init__()
        conv1 = nn.Conv2d(c_in, width, 7, 2, 3, bias=False)
        nn.init.kaiming_normal_(conv1.weight, mode="fan_out", nonlinearity="relu")
        self.stem = nn.Sequential(conv1, nn.BatchNorm2d(width), nn.ReLU(inplace=True))
        self.trunk = Trunk(width, blocks)
        self.heads = nn.ModuleList(ReferenceHead(width, c) for c in head_channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        size = x.shape[-2:]
        x1, x3 = self.trunk(self.stem(x))
        return [head(x1, x3, size) for head in self.heads]


class FastDecoder(nn.Module):
    """The fast decoder (see the module docstring); ``stem`` and ``from_stem`` are public for fusion at H/2."""

    def __init__(self, c_in: int, width: int, blocks: int, head_channels: Sequence[int]) -> None:
        super().__init__()
        self.head_channels = tuple(int(c) for c in head_channels)
        self.stem = conv_bn_relu(c_in, width, 3, 2)
        nn.init.kaiming_normal_(self.stem[0].weight, mode="fan_out", nonlinearity="relu")  # type: ignore[arg-type]
        self.trunk = Trunk(width, blocks)
        self.lateral = conv_bn_relu(4 * width, 2 * width, 1)
        self.up1 = nn.Sequential(conv_bn_relu(3 * width, 2 * width), conv_bn_relu(2 * width, width))
        self.conv = conv_bn_relu(width, width)
        self.heads = nn.ModuleList(nn.Conv2d(width, c, 1) for c in self.head_channels)

    def from_stem(self, x: Tensor, size: Sequence[int]) -> list[Tensor]:
        """Heads from stem-level features (B, w, H/2, W/2), at full size ``size`` = (H, W)."""
        x1, x3 = self.trunk(x)
        x = torch.cat([x1, resize_to(self.lateral(x3), x1.shape[-2:])], dim=1)
        # back to NCHW once, on w channels, so that the heads' outputs are contiguous without copies
        x = self.conv(resize_to(self.up1(x), size)).contiguous()
        return [head(x) for head in self.heads]

    def stem_features(self, x: Tensor, extra: Tensor | None = None) -> Tensor:
        """Stem output (B, w, ⌈H/2⌉, ⌈W/2⌉); ``extra`` (same shape) is added before its BN + ReLU.

        Adding a second input's convolution there equals one convolution over the concatenated inputs,
        without building the concatenated tensor.
        """
        y = self.stem[0](x)
        if extra is not None:
            y = y + extra
        return self.stem[2](self.stem[1](y))

    def forward(self, x: Tensor, extra: Tensor | None = None) -> list[Tensor]:
        return self.from_stem(self.stem_features(x, extra), x.shape[-2:])
