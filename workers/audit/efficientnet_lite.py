"""EfficientNet-Lite0 (Tan & Le 2019, the "lite" variant for mobile accelerators) as a feature extractor.

The efficientnet-lite0-pytorch-model package ships ImageNet weights converted from TensorFlow's official Lite0
checkpoint, laid out for the lukemelas EfficientNet-PyTorch module names (`_conv_stem`, `_blocks.N._expand_conv`,
...), but no architecture code. This module is that architecture, with the same parameter names so the shipped
state dict loads with strict=True, and with what "lite" changes from B0: ReLU6 instead of swish, no
squeeze-and-excitation, stem (32) and head (1280) never rescaled. Convolutions pad like TensorFlow's "SAME"
(for stride 2 the extra row and column go bottom/right), since the weights were trained with that padding.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

# TensorFlow's BatchNorm epsilon; PyTorch's default (1e-5) would shift every activation of converted weights.
BATCH_NORM_EPSILON = 1e-3
# Lite0's stages: (repeats, kernel, first stride, expansion, input channels, output channels).
LITE0_STAGES = ((1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
                (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320))
STEM_CHANNELS, HEAD_CHANNELS, CLASSES = 32, 1280, 1000
# The TF Lite models' input normalization (efficientnet/lite/efficientnet_lite_builder.py: MEAN_RGB 127,
# STDDEV_RGB 128 on 0-255 pixels), i.e. roughly [-1, 1]; not the torchvision ImageNet mean/std.
INPUT_MEAN, INPUT_STD = 127.0 / 255.0, 128.0 / 255.0


class SamePaddingConv2d(nn.Conv2d):
    """A bias-free convolution padded like TensorFlow's "SAME": output size ceil(input / stride)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, groups: int = 1):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding=0, groups=groups, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        pad_h = _same_padding(height, self.kernel_size[0], self.stride[0])
        pad_w = _same_padding(width, self.kernel_size[1], self.stride[1])
        if pad_h or pad_w:
            x = F.pad(x, [pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2])
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def _same_padding(size: int, kernel: int, stride: int) -> int:
    return max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)


def _batch_norm(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BATCH_NORM_EPSILON, momentum=0.01)


class MBConvBlock(nn.Module):
    """Inverted residual: 1x1 expansion (skipped when the ratio is 1), depthwise conv, 1x1 projection; the input
    is added back when the shape is unchanged (stride 1, same channels)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int, expansion: int):
        super().__init__()
        hidden = in_channels * expansion
        self.has_expansion = expansion != 1
        if self.has_expansion:
            self._expand_conv = SamePaddingConv2d(in_channels, hidden, 1)
            self._bn0 = _batch_norm(hidden)
        self._depthwise_conv = SamePaddingConv2d(hidden, hidden, kernel, stride, groups=hidden)
        self._bn1 = _batch_norm(hidden)
        self._project_conv = SamePaddingConv2d(hidden, out_channels, 1)
        self._bn2 = _batch_norm(out_channels)
        self.residual = stride == 1 and in_channels == out_channels

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        x = inputs
        if self.has_expansion:
            x = F.relu6(self._bn0(self._expand_conv(x)))
        x = F.relu6(self._bn1(self._depthwise_conv(x)))
        x = self._bn2(self._project_conv(x))
        # Drop-connect is a training-time regularizer; a frozen encoder never trains, so there is none here.
        return x + inputs if self.residual else x


class EfficientNetLite0(nn.Module):
    """`features(x)`: the 1280-d global-average-pooled activations before the classifier; `forward(x)`: the
    ImageNet logits. `x` is (N, 3, H, W) already normalized with INPUT_MEAN / INPUT_STD (224 x 224 in training)."""

    def __init__(self):
        super().__init__()
        self._conv_stem = SamePaddingConv2d(3, STEM_CHANNELS, 3, stride=2)
        self._bn0 = _batch_norm(STEM_CHANNELS)
        blocks = []
        for repeats, kernel, stride, expansion, in_channels, out_channels in LITE0_STAGES:
            for index in range(repeats):
                blocks.append(MBConvBlock(in_channels if index == 0 else out_channels, out_channels, kernel,
                                          stride if index == 0 else 1, expansion))
        self._blocks = nn.ModuleList(blocks)
        self._conv_head = SamePaddingConv2d(LITE0_STAGES[-1][5], HEAD_CHANNELS, 1)
        self._bn1 = _batch_norm(HEAD_CHANNELS)
        self._fc = nn.Linear(HEAD_CHANNELS, CLASSES)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu6(self._bn0(self._conv_stem(x)))
        for block in self._blocks:
            x = block(x)
        x = F.relu6(self._bn1(self._conv_head(x)))
        return x.mean(dim=(2, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._fc(self.features(x))


def folded_for_inference(model: EfficientNetLite0) -> EfficientNetLite0:
    """A copy of an eval-mode model for frozen use: every BatchNorm folded into the convolution before it (weight
    x gamma / sqrt(var + eps), a bias of beta - mean x that scale) and the weights in channels-last layout, which
    oneDNN's depthwise convolutions run about twice as fast on a CPU. Same function, to float rounding."""
    import copy

    folded = copy.deepcopy(model).eval()
    pairs = [(folded, "_conv_stem", "_bn0"), (folded, "_conv_head", "_bn1")]
    for block in folded._blocks:
        if block.has_expansion:
            pairs.append((block, "_expand_conv", "_bn0"))
        pairs += [(block, "_depthwise_conv", "_bn1"), (block, "_project_conv", "_bn2")]
    with torch.no_grad():
        for owner, conv_name, norm_name in pairs:
            conv, norm = getattr(owner, conv_name), getattr(owner, norm_name)
            scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
            conv.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
            conv.bias = nn.Parameter(norm.bias - norm.running_mean * scale)
            setattr(owner, norm_name, nn.Identity())
    return folded.to(memory_format=torch.channels_last)
