"""The segmentation network: a ResNet-18 encoder (He et al. 2016) with a light FPN decoder.

Built from torch.nn (torchvision does not import beside this torch build). About 11.2 M
parameters in the encoder, as in the seed paper, plus about 0.2 M in the decoder. Only the
training script imports this module; inference runs the exported ONNX file with onnxruntime.

The FPN stops at stride 4, which is too coarse for the debris that matters most here: a pipe is
2 to 5 pixels wide in a survey image. Two U-Net style steps bring the stride-4 map back to full
resolution, joined with the stem's stride-2 features and then with the image itself, so that thin
objects keep their width instead of being smeared by a 4x bilinear upsample.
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


def conv_bn_relu(inputs: int, outputs: int) -> nn.Sequential:
    conv = nn.Conv2d(inputs, outputs, 3, 1, 1, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(outputs), nn.ReLU(inplace=True))


class ResNet18Encoder(nn.Module):
    """Returns the feature maps at strides 2 (the stem, 64 channels), 4, 8, 16 and 32 (64 to 512)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1)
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
        features = [x]
        x = self.pool(x)
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        return features


class SegNet(nn.Module):
    """ResNet-18 + FPN + full-resolution refinement: logits (N, classes, H, W); sides must divide by 32."""

    def __init__(self, n_classes: int, width: int = 96) -> None:
        super().__init__()
        self.encoder = ResNet18Encoder()
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in (64, 128, 256, 512))
        self.smooth = conv_bn_relu(width, width)
        self.reduce = nn.Conv2d(width, 48, 1)
        self.stem_lateral = nn.Conv2d(64, 32, 1)
        self.refine_half = conv_bn_relu(48 + 32, 24)
        # No batch norm at full resolution: on the CPU it costs more than the convolution it follows.
        self.refine_full = nn.Sequential(nn.Conv2d(24 + 3, 16, 3, 1, 1), nn.ReLU(inplace=True))
        self.head = nn.Conv2d(16, n_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        stem, *features = self.encoder(x)
        top = self.lateral[3](features[3])
        for level in (2, 1, 0):
            top = F.interpolate(top, size=features[level].shape[-2:], mode="nearest") + self.lateral[level](
                features[level]
            )
        top = self.reduce(self.smooth(top))
        top = F.interpolate(top, size=stem.shape[-2:], mode="bilinear", align_corners=False)
        top = self.refine_half(torch.cat([top, self.stem_lateral(stem)], 1))
        top = F.interpolate(top, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(self.refine_full(torch.cat([top, x], 1)))


def load_folded_onnx(model: SegNet, path: str) -> None:
    """Start `model` from the weights of an exported float ONNX file of this network.

    The export folds each batch norm into the convolution before it, so the file holds one weight and one
    bias per convolution. They go into the convolutions in the order the network runs them (which is the
    order of the ONNX graph's Conv nodes, checked by shape), and each folded batch norm (the module the
    network runs right after a convolution without bias) becomes the identity plus that bias. Fine-tuning
    from here must keep the batch norms in eval mode (`freeze_batch_norm`): their running statistics are
    those of the folded weights. The per-class logit offsets the calibration
    added after the head are not taken: training learns raw logits, and the offsets are fitted again after.
    """
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(path).graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    ran: list[str] = []  # convolutions and batch norms, in the order the network runs them
    modules = dict(model.named_modules())
    hooks = [m.register_forward_pre_hook(lambda _m, _x, name=name: ran.append(name))
             for name, m in modules.items() if isinstance(m, (nn.Conv2d, nn.BatchNorm2d))]  # fmt: skip
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, 3, 64, 64))
    for hook in hooks:
        hook.remove()
    order = [name for name in ran if isinstance(modules[name], nn.Conv2d)]
    if len(order) != len(convs):
        raise ValueError(f"{path}: {len(convs)} convolutions, this network has {len(order)}")
    with torch.no_grad():
        for name, node in zip(order, convs, strict=True):
            conv = modules[name]
            weight = torch.from_numpy(weights[node.input[1]].copy())
            bias = torch.from_numpy(weights[node.input[2]].copy())
            if tuple(conv.weight.shape) != tuple(weight.shape):
                raise ValueError(f"{path}: {name} is {tuple(conv.weight.shape)}, the file's is {tuple(weight.shape)}")
            conv.weight.copy_(weight)
            if conv.bias is not None:
                conv.bias.copy_(bias)
                continue
            after = ran.index(name) + 1
            norm = modules[ran[after]] if after < len(ran) else None
            if not isinstance(norm, nn.BatchNorm2d):
                raise ValueError(f"{path}: {name} has no bias and no batch norm after it")
            norm.weight.fill_(1.0)
            norm.bias.copy_(bias)
            norm.running_mean.zero_()
            norm.running_var.fill_(1.0 - norm.eps)
    model.train(was_training)


def freeze_batch_norm(model: nn.Module) -> None:
    """Batch norms in eval mode (running statistics fixed; their scale and shift still learn)."""
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.eval()
