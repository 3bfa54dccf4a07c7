"""The ResNet-152 prefix (conv1 … layer2) with torchvision's parameter names, built without torchvision."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

RESNET_PREFIXES = ("conv1.", "bn1.", "layer1.", "layer2.")


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (stride on the 3×3 convolution), expansion 4."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != out:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, out, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """conv1-bn-relu, conv2-bn-relu, conv3-bn, + identity, relu."""
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


class ResNetPrefix(nn.Module):
    """conv1 7×7/2, bn1, relu, max-pool /2, layer1, layer2 (/2): (B, 3, H, W) → (B, 8·width, H/8, W/8)."""

    def __init__(self, width: int = 64, layers: tuple[int, int] = (3, 8)) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._layer(width, width, layers[0], 1)
        self.layer2 = self._layer(width * 4, width * 2, layers[1], 2)
        self.out_channels = width * 8
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Zero-init the last BN of each block so every residual block starts as the identity;
        # this helps training from scratch, which is the normal case here.
        for m in self.modules():
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)

    @staticmethod
    def _layer(inplanes: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
        mods = [Bottleneck(inplanes, planes, stride)]
        mods += [Bottleneck(planes * 4, planes) for _ in range(blocks - 1)]
        return nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The feature map after layer2."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer2(self.layer1(x))


def read_resnet_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The conv1/bn1/layer1/layer2 entries of a torchvision-named ResNet state_dict file."""
    p = Path(path)
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such ResNet weights file") from None
    except Exception as exc:
        raise ValueError(f"{p}: not a torch state_dict file ({type(exc).__name__}: {exc})") from None
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise ValueError(f"{p}: expected a state_dict (names to tensors), got {type(obj).__name__}")
    return {k: v for k, v in obj.items() if k.startswith(RESNET_PREFIXES)}


def load_resnet_prefix(module: ResNetPrefix, state: dict[str, torch.Tensor], source: str) -> int:
    """Copy torchvision-named weights into `module`; ValueError naming the first missing or misshapen key."""
    own = module.state_dict()
    for key, tensor in own.items():
        if key not in state:
            raise ValueError(f"{source}: ResNet weights lack {key!r}")
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise ValueError(
                f"{source}: {key!r} has shape {tuple(state[key].shape)}, the model needs "
                f"{tuple(tensor.shape)}"
            )
    module.load_state_dict({k: state[k] for k in own}, strict=True)
    return len(own)
