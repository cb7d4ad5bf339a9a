"""The segmentation network: a ResNet-18 encoder (He et al. 2016) with a light FPN decoder.

Built from torch.nn (torchvision does not import beside this torch build). About 11.2 M
parameters in the encoder, as in the seed paper, plus 0.9 M in the decoder. Only the training
script imports this module; inference runs the exported ONNX file with onnxruntime.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812


class BasicBlock(nn.Module):
    def __init__(self, inputs: int, outputs: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inputs, outputs, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(outputs)
        self.conv2 = nn.Conv2d(outputs, outputs, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(outputs)
        self.down = None
        if stride != 1 or inputs != outputs:
            self.down = nn.Sequential(nn.Conv2d(inputs, outputs, 1, stride, bias=False), nn.BatchNorm2d(outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.down is None else self.down(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """Returns the feature maps at strides 4, 8, 16 and 32 (64, 128, 256, 512 channels)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)
        )
        widths = (64, 128, 256, 512)
        layers = []
        inputs = 64
        for index, width in enumerate(widths):
            stride = 1 if index == 0 else 2
            layers.append(nn.Sequential(BasicBlock(inputs, width, stride), BasicBlock(width, width)))
            inputs = width
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        features = []
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        return features


class SegNet(nn.Module):
    """ResNet-18 + FPN: per-pixel logits (N, classes, H, W) for inputs whose sides divide by 32."""

    def __init__(self, n_classes: int, width: int = 96) -> None:
        super().__init__()
        self.encoder = ResNet18Encoder()
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in (64, 128, 256, 512))
        self.smooth = nn.Sequential(
            nn.Conv2d(width, width, 3, 1, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True)
        )
        self.head = nn.Conv2d(width, n_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = self.encoder(x)
        top = self.lateral[3](features[3])
        for level in (2, 1, 0):
            top = F.interpolate(top, size=features[level].shape[-2:], mode="nearest") + self.lateral[level](
                features[level]
            )
        logits = self.head(self.smooth(top))
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
