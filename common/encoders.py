"""Image encoders shared by the teacher, the student and the baselines: (B, C, H, W) -> (B, D).

- `small_cnn`: four strided convolutions and a 2x4 spatial pooling (so where an obstacle is in
  the view survives), D = 256; trains in minutes on a CPU (the `cpu` preset's default).
- `resnet18`, `resnet50`: the paper's encoders, written so that their `state_dict` keys equal
  torchvision's (`conv1`, `bn1`, `layer1.0.conv1`, ..., `fc`), so a torchvision ImageNet `.pth`
  file loads with `load_pretrained`; D = 512 / 2048 (global average pool, `fc` removed).
- `none`: no image at all, D = 0 (the blind control: a student that sees only its goal history).
  torchvision itself is not a dependency and nothing is downloaded.

A 1-channel (depth) encoder started from RGB weights gets its first convolution's weights summed
over the three input channels: its response to a grey image equals the RGB network's.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn

from common.cli import user_error

ENCODERS = ("small_cnn", "resnet18", "resnet50", "none")


class SmallCNN(nn.Module):
    def __init__(self, in_channels: int, out_dim: int = 256):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, 32, 5, stride=2, padding=2), nn.BatchNorm2d(32), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
            nn.Conv2d(64, 128, 3, stride=2, padding=1), nn.BatchNorm2d(128), nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d((2, 4)))
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(128 * 2 * 4, out_dim), nn.ReLU(inplace=True))
        self.out_dim = out_dim

    def forward(self, x):  # (B, C, H, W) -> (B, out_dim)
        return self.fc(self.features(x))


class NoImage(nn.Module):
    """The blind control's 'encoder': ignores the image, (B, C, H, W) -> (B, 0)."""
    out_dim = 0

    def forward(self, x):
        return x.new_zeros(x.shape[0], 0)


def _conv3x3(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = _conv3x3(cin, planes, stride), nn.BatchNorm2d(planes)
        self.conv2, self.bn2 = _conv3x3(planes, planes), nn.BatchNorm2d(planes)
        self.relu, self.downsample = nn.ReLU(inplace=True), downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(cin, planes, 1, bias=False), nn.BatchNorm2d(planes)
        self.conv2, self.bn2 = _conv3x3(planes, planes, stride), nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu, self.downsample = nn.ReLU(inplace=True), downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet(nn.Module):
    """torchvision's ResNet layout; with num_classes=None the classifier is dropped."""

    def __init__(self, block, layers, in_channels=3, num_classes: int | None = None):
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1, self.relu = nn.BatchNorm2d(64), nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._layer(block, 64, layers[0])
        self.layer2 = self._layer(block, 128, layers[1], stride=2)
        self.layer3 = self._layer(block, 256, layers[2], stride=2)
        self.layer4 = self._layer(block, 512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = 512 * block.expansion
        self.fc = nn.Linear(self.out_dim, num_classes) if num_classes else nn.Identity()

    def _layer(self, block, planes, blocks, stride=1):
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride=stride, bias=False),
                                       nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x):  # (B, C, H, W) -> (B, out_dim) (or (B, num_classes) with a classifier)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet18(in_channels=3, num_classes=None):
    return ResNet(BasicBlock, [2, 2, 2, 2], in_channels, num_classes)


def resnet50(in_channels=3, num_classes=None):
    return ResNet(Bottleneck, [3, 4, 6, 3], in_channels, num_classes)


def load_pretrained(model: ResNet, path) -> None:
    """Load a torchvision ResNet state_dict file (weights only); the classifier is skipped and a
    1-channel first convolution takes the RGB kernels summed over their input channels."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights {path} do not exist (a torchvision ResNet .pth file)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    conv1 = model.conv1.weight
    if state["conv1.weight"].shape[1] == 3 and conv1.shape[1] == 1:
        state["conv1.weight"] = state["conv1.weight"].sum(dim=1, keepdim=True)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"pretrained weights {path} do not fit this ResNet: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}")


PRETRAINED_SOURCE = ("a torchvision ResNet state_dict .pth with ImageNet weights, saved once on a machine with torchvision: "
                     "torch.save(torchvision.models.resnet18(weights='IMAGENET1K_V1').state_dict(), 'resnet18.pth')")


def resolve_pretrained(value: str, encoder: str, preset: str) -> str | None:
    """--pretrained as the training stages read it: a file, '' (not given) or 'none' (from scratch, on
    purpose). The paper preset starts its ResNets from ImageNet weights (paper IV-A) and refuses to
    start without a file or 'none'. Returns the file, or None; a bad value is a one-line user error."""
    if value == "none":
        return None
    if not value:
        if preset == "paper" and encoder in ("resnet18", "resnet50"):
            user_error(f"--preset paper starts its {encoder} from ImageNet weights, as the paper does: pass "
                       f"--pretrained PATH ({PRETRAINED_SOURCE}), or --pretrained none to train from scratch on purpose")
        return None
    if encoder not in ("resnet18", "resnet50"):
        user_error(f"--pretrained {value}: applies to --encoder resnet18 or resnet50, not {encoder}")
    if not Path(value).is_file():
        user_error(f"--pretrained {value} does not exist; expected {PRETRAINED_SOURCE}")
    return value


def make_encoder(name: str, in_channels: int, pretrained=None) -> nn.Module:
    """An encoder by name; it has `.out_dim`. pretrained: a torchvision .pth for the ResNets."""
    if name == "small_cnn":
        if pretrained:
            raise ValueError("--pretrained applies to resnet18/resnet50, not small_cnn")
        return SmallCNN(in_channels)
    if name == "none":
        if pretrained:
            raise ValueError("--pretrained does not apply to --encoder none (no image encoder)")
        return NoImage()
    if name in ("resnet18", "resnet50"):
        model = (resnet18 if name == "resnet18" else resnet50)(in_channels)
        if pretrained:
            load_pretrained(model, pretrained)
        return model
    raise ValueError(f"unknown encoder {name!r}; allowed: {ENCODERS}")
