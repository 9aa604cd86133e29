"""Image backbone: a ResNet (18/34/50) in torchvision's module layout, an FPN, and the per-frame features.

The ResNet's modules carry torchvision's names (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``layer1.0.downsample.0``, ``fc``), so a torchvision-format ImageNet state dict loads with strict key
matching through `ResNet.load_pretrained` (a local file, ``torch.load(weights_only=True)``; nothing is
downloaded). ``fc`` is kept only so that such a file matches strictly; the forward pass never uses it.

`ImageEncoder` = ImageNet normalisation + ResNet + FPN; it maps the N camera images of one frame to
`FrameFeatures`, which a streaming caller caches per history frame (see ``GEM.encode``).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gem_core.config import ModelConfig

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

# depth -> (block type is bottleneck, blocks per stage)
_RESNET_LAYOUT: dict[int, tuple[bool, tuple[int, int, int, int]]] = {
    18: (False, (2, 2, 2, 2)),
    34: (False, (3, 4, 6, 3)),
    50: (True, (3, 4, 6, 3)),
}


class BasicBlock(nn.Module):
    """torchvision's ``BasicBlock`` (ResNet-18/34): two 3x3 convolutions and a residual."""

    expansion = 1

    def __init__(self, in_channels: int, width: int, stride: int = 1) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(width, width, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """torchvision's ``Bottleneck`` (ResNet-50, v1.5: the stride sits on the 3x3 convolution)."""

    expansion = 4

    def __init__(self, in_channels: int, width: int, stride: int = 1) -> None:
        super().__init__()
        out_channels = width * self.expansion
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet-18/34/50 with torchvision's parameter names; returns the stride 8/16/32 stage outputs.

    Args:
        depth: 18, 34 or 50.
    """

    def __init__(self, depth: int) -> None:
        super().__init__()
        if depth not in _RESNET_LAYOUT:
            raise ValueError(f"ResNet depth must be one of {sorted(_RESNET_LAYOUT)}, got {depth}")
        bottleneck, counts = _RESNET_LAYOUT[depth]
        block = Bottleneck if bottleneck else BasicBlock
        self.depth = depth
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_channels = 64
        stages = []
        for i, (count, width) in enumerate(zip(counts, (64, 128, 256, 512))):
            blocks = []
            for j in range(count):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(block(in_channels, width, stride))
                in_channels = width * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512 * block.expansion, 1000)  # kept for strict torchvision key matching only
        # Output channels of layer2/3/4 (strides 8, 16, 32).
        self.out_channels: tuple[int, int, int] = tuple(w * block.expansion for w in (128, 256, 512))  # type: ignore[assignment]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """x: [B, 3, H, W] normalised images -> (C3 [B, c3, H/8, W/8], C4 [.., H/16, ..], C5 [.., H/32, ..])."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return c3, c4, c5

    def load_pretrained(self, path: str | Path) -> None:
        """Load a torchvision-format ResNet state dict from a local file, strict key matching.

        Args:
            path: a ``.pth``/``.pt`` file holding a state dict (or ``{"state_dict": ...}``) saved from
                ``torchvision.models.resnet{18,34,50}``; loaded with ``torch.load(weights_only=True)``.

        Raises:
            FileNotFoundError: if ``path`` does not exist.
            ValueError: if keys or shapes do not match this ResNet's depth (naming the file).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ResNet weights file {path} does not exist")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (RuntimeError, EOFError, OSError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{path} is not a torch state-dict file ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ValueError(f"{path} does not hold a state dict (got {type(state).__name__})")
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        if missing or unexpected:
            raise ValueError(
                f"{path} does not match a torchvision ResNet-{self.depth}: missing keys {missing[:5]}"
                f"{' ...' if len(missing) > 5 else ''}, unexpected keys {unexpected[:5]}"
                f"{' ...' if len(unexpected) > 5 else ''}")
        bad = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
        if bad:
            raise ValueError(f"{path}: shape mismatch for ResNet-{self.depth} keys {bad[:5]}, e.g. {bad[0]} "
                             f"{tuple(state[bad[0]].shape)} vs {tuple(own[bad[0]].shape)}")
        self.load_state_dict(state, strict=True)


class FPN(nn.Module):
    """Feature pyramid over C3/C4/C5: lateral 1x1, top-down nearest upsampling, 3x3 output convs.

    Args:
        in_channels: channels of C3, C4, C5.
        channels: C, output channels of every level.
    """

    def __init__(self, in_channels: tuple[int, int, int], channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1) for _ in in_channels)

    def forward(self, feats: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """(C3, C4, C5) -> (P3, P4, P5), each [B, C, H_l, W_l] at strides 8, 16, 32."""
        lat = [conv(f) for conv, f in zip(self.lateral, feats)]
        for i in (1, 0):
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        return tuple(conv(x) for conv, x in zip(self.output, lat))  # type: ignore[return-value]


@dataclass
class FrameFeatures:
    """Multi-scale image features of one frame's N cameras (the unit of the streaming cache).

    Attributes:
        levels: per FPN level used by the sampler, [B, N, C, H_l, W_l].
        strides: the levels' strides in pixels (e.g. (8, 16, 32)).
        image_size: (H, W) pixels of the images the features came from (intrinsics refer to these).
        depth: [B, N, NB, H/8, W/8] per-pixel depth distribution (softmax over ``ModelConfig.depth_bins`` bins)
            of a model with a depth head, else None.
    """

    levels: tuple[Tensor, ...]
    strides: tuple[int, ...]
    image_size: tuple[int, int]
    depth: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.levels[0].shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.levels[0].shape[1])

    def tensors(self) -> tuple[Tensor, ...]:
        """The levels, then the depth distribution if there is one (a flat tuple for traced / exported graphs)."""
        return self.levels + (() if self.depth is None else (self.depth,))

    @classmethod
    def from_tensors(cls, tensors, strides: tuple[int, ...], image_size: tuple[int, int],
                     has_depth: bool) -> FrameFeatures:
        """Inverse of `tensors`: ``len(strides)`` levels, then the depth distribution when ``has_depth``."""
        tensors = tuple(tensors)
        if len(tensors) != len(strides) + int(has_depth):
            raise ValueError(f"FrameFeatures.from_tensors: {len(tensors)} tensors for {len(strides)} levels"
                             f"{' + depth' if has_depth else ''}")
        return cls(tensors[:len(strides)], tuple(strides), tuple(image_size), tensors[-1] if has_depth else None)

    def detach(self) -> FrameFeatures:
        return FrameFeatures(tuple(x.detach() for x in self.levels), self.strides, self.image_size,
                             None if self.depth is None else self.depth.detach())

    def to(self, device: torch.device | str) -> FrameFeatures:
        return FrameFeatures(tuple(x.to(device) for x in self.levels), self.strides, self.image_size,
                             None if self.depth is None else self.depth.to(device))


ENCODER_PRECISIONS = ("auto", "float32", "bfloat16")


def _cpu_has(probe: str) -> bool:
    """torch.cpu's feature probe ``probe`` (private torch API: False where this torch lacks it)."""
    try:
        return bool(getattr(torch.cpu, probe)())
    except (AttributeError, RuntimeError):
        return False


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (Sapphire Rapids and later), where bfloat16 convolutions are fast."""
    return _cpu_has("_is_amx_tile_supported")


def encoder_inference_dtype(precision: str, device: torch.device | str) -> torch.dtype:
    """The encoder's inference dtype for a precision setting ("auto", "float32" or "bfloat16") on ``device``.

    "auto" is bfloat16 on a CPU with AMX tiles (Sapphire Rapids and later: oneDNN's bf16 convolutions are
    ~3x faster there, and the shipped model scores the same to 0.01 points) and float32 everywhere else
    (older CPUs emulate bf16 slowly; on CUDA float32 has not been measured against it).

    Raises:
        ValueError: an unknown setting, or bfloat16 on a CPU without bf16 support.
    """
    if precision not in ENCODER_PRECISIONS:
        raise ValueError(f"encoder precision must be one of {ENCODER_PRECISIONS}, got {precision!r}")
    dev = torch.device(device)
    if precision == "float32":
        return torch.float32
    if precision == "auto":
        return torch.bfloat16 if dev.type == "cpu" and cpu_has_amx() else torch.float32
    if dev.type == "cpu" and not (_cpu_has("_is_avx512_bf16_supported") or _cpu_has("_is_amx_tile_supported")):
        raise ValueError("encoder precision bfloat16: this CPU has neither AVX-512-BF16 nor AMX")
    return torch.bfloat16


class ImageEncoder(nn.Module):
    """ImageNet normalisation + ResNet + FPN: camera images of one frame -> `FrameFeatures`."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.resnet = ResNet(cfg.backbone_depth)
        self.fpn = FPN(self.resnet.out_channels, cfg.fpn_channels)
        self.strides = tuple(cfg.fpn_strides)
        self.frozen_bn = cfg.backbone_frozen_bn
        # Depth head on the stride-8 level (ModelConfig.depth_bins > 0): logits of the per-pixel depth bins.
        self.depth_head = None if not cfg.depth_bins else nn.Sequential(
            nn.Conv2d(cfg.fpn_channels, cfg.fpn_channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.fpn_channels, cfg.depth_bins, 1))
        if self.depth_head is not None:  # start uniform over the bins (the loss starts at log(bins))
            nn.init.zeros_(self.depth_head[-1].weight)
            nn.init.zeros_(self.depth_head[-1].bias)
        self.inference_dtype = torch.float32  # see set_inference_dtype / set_training_dtype
        self.training_dtype = torch.float32
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> ImageEncoder:
        super().train(mode)
        if mode and self.frozen_bn:
            for m in self.resnet.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def set_inference_dtype(self, dtype: torch.dtype) -> ImageEncoder:
        """Compute dtype of the ResNet + FPN in eval mode: torch.float32 (default) or torch.bfloat16.

        bfloat16 runs the convolutions under ``torch.autocast`` with channels-last weights and activations
        (oneDNN's AMX / AVX-512-BF16 kernels on CPUs that have them, ~3x faster there); the features handed on
        are float32 again, so the refiner, the heads and the splat stay in float32.
        """
        self.inference_dtype = self._check_dtype(dtype)
        self._set_layout()
        return self

    def set_training_dtype(self, dtype: torch.dtype) -> ImageEncoder:
        """The same for train mode (mixed precision: float32 weights and gradients, bf16 convolutions)."""
        self.training_dtype = self._check_dtype(dtype)
        self._set_layout()
        return self

    @staticmethod
    def _check_dtype(dtype: torch.dtype) -> torch.dtype:
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"encoder compute dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        return dtype

    def _set_layout(self) -> None:
        low = torch.bfloat16 in (self.inference_dtype, self.training_dtype)
        self.to(memory_format=torch.channels_last if low else torch.contiguous_format)

    def forward(self, images: Tensor) -> FrameFeatures:
        """images: [B, N, 3, H, W] RGB in [0, 1] -> `FrameFeatures` with levels [B, N, C, H/s, W/s]."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N, 3, H, W] RGB in [0, 1], got shape {tuple(images.shape)}")
        b, n, _, h, w = images.shape
        x = (images.reshape(b * n, 3, h, w) - self.mean) / self.std
        dtype = self.training_dtype if self.training else self.inference_dtype
        depth_logits = None
        if dtype != torch.float32:
            with torch.autocast(device_type=x.device.type, dtype=dtype):
                pyramid = self.fpn(self.resnet(x.contiguous(memory_format=torch.channels_last)))
                if self.depth_head is not None:
                    depth_logits = self.depth_head(pyramid[0]).float().contiguous()
            pyramid = tuple(p.float().contiguous() for p in pyramid)
        else:
            pyramid = self.fpn(self.resnet(x))
            if self.depth_head is not None:
                depth_logits = self.depth_head(pyramid[0])
        by_stride = dict(zip((8, 16, 32), pyramid))
        levels = tuple(by_stride[s].reshape(b, n, *by_stride[s].shape[1:]) for s in self.strides)
        depth = None
        if depth_logits is not None:
            depth = torch.softmax(depth_logits, dim=1).reshape(b, n, *depth_logits.shape[1:])
        return FrameFeatures(levels=levels, strides=self.strides, image_size=(h, w), depth=depth)


__all__ = ["ENCODER_PRECISIONS", "cpu_has_amx", "encoder_inference_dtype", "IMAGENET_MEAN", "IMAGENET_STD", "BasicBlock",
           "Bottleneck", "ResNet", "FPN", "FrameFeatures", "ImageEncoder"]
