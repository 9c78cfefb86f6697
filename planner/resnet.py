"""Image encoders for the lane-ID image stack (torchvision is not used; written here).

Both encoders map a (B, C, H, W) image stack to one feature vector per sample, (B, out_dim):

- `ResNet18`: He et al. 2016, the paper's choice. Same layout as torchvision's resnet18
  (7x7/2 stem conv, 3x3/2 max-pool, four stages of two BasicBlocks with 64/128/256/512 channels,
  global average pool) but with a configurable number of input channels (6 here: one channel per
  history frame) and no classification layer. out_dim = 512. 11.19 M parameters with 6 channels.
- `SmallCNN`: the CPU preset. A stem, then 3x3 stride-2 conv + BatchNorm + ReLU layers, then a global
  average pool. out_dim = channels[-1]. The stem is the first layer: stem "conv3x3" is one more 3x3
  stride-2 layer; stem "patch4" is a 4x4 stride-4 patchify conv (as in ViT / ConvNeXt; the 50 columns are
  padded to 52), which sees every pixel once and leaves a 4x smaller first feature map. With channels
  (16, 32, 32) the patch4 encoder trains 1.7x as fast as the conv3x3 one with (8, 16, 32, 32) on one core
  (fp32 and bf16, forward + backward, batch 256: 53 vs 90 ms, 34 vs 59 ms).

Any input size works (global average pooling); the real input is 100 x 50 (rows x columns).
"""

from __future__ import annotations

import torch
import torch.nn as nn

IMAGE_ENCODERS = ("resnet18", "small_cnn")


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual connection (1x1 projection when the shape changes)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv3x3(in_channels, out_channels, stride)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = conv3x3(out_channels, out_channels)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, H, W)
        identity = x if self.downsample is None else self.downsample(x)  # (B, C_out, H', W')
        out = self.relu(self.bn1(self.conv1(x)))  # (B, C_out, H', W')
        out = self.bn2(self.conv2(out))  # (B, C_out, H', W')
        return self.relu(out + identity)  # (B, C_out, H', W')


class ResNet18(nn.Module):
    """ResNet-18 feature extractor: (B, in_channels, H, W) -> (B, 512)."""

    stage_channels = (64, 128, 256, 512)
    blocks_per_stage = (2, 2, 2, 2)

    def __init__(self, in_channels: int = 6):
        super().__init__()
        # torchvision's stem is conv, BN, ReLU, max-pool. Max-pooling and ReLU commute (both are monotone:
        # max(relu(a), relu(b)) == relu(max(a, b)), exactly, and the backward passes route the same
        # gradients), so the ReLU runs after the pool, on a 4x smaller tensor: the same function, and for
        # the paper preset's fp32 training step (batch 256) the stem's ReLU and its backward pass no longer
        # sweep the largest activation, (B, 64, 50, 25), about 82 MB. The module indices stay those of a
        # checkpoint from before (stem.0 conv, stem.1 BN; the pool and the ReLU hold no weights).
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
            nn.ReLU(inplace=True),
        )
        stages = []
        channels = 64
        for stage_index, (out_channels, n_blocks) in enumerate(zip(self.stage_channels, self.blocks_per_stage)):
            stride = 1 if stage_index == 0 else 2
            blocks = [BasicBlock(channels, out_channels, stride)]
            blocks += [BasicBlock(out_channels, out_channels) for _ in range(n_blocks - 1)]
            stages.append(nn.Sequential(*blocks))
            channels = out_channels
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = channels
        # Stages from this index on get their input in contiguous (NCHW) memory; len(stages) = none does.
        # use_cpu_layout() sets it; the value stores no weight, so a checkpoint loads into either layout.
        self.contiguous_from_stage = len(stages)
        for module in self.modules():  # torchvision's initialisation
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def use_cpu_layout(self) -> "ResNet18":
        """The memory layout oneDNN trains fastest on a CPU (in place; values unchanged): the stem and the first
        two stages in channels_last, the last two (256 and 512 channels on 7 x 4 and 4 x 2 maps for the 100 x 50
        input) in contiguous NCHW, where oneDNN's NHWC convolutions are slow on such small maps (the 512-channel
        3x3 convolution's forward + backward is about a third faster in NCHW there). In fp32 the encoder trains
        about a tenth faster this way than in channels_last everywhere; in bf16 the two are level (`hwysim bench`
        keys train_samples_per_s_paper_cpu and train_samples_per_s_paper_cpu_bf16)."""
        self.to(memory_format=torch.channels_last)
        self.contiguous_from_stage = 2
        for stage in self.stages[self.contiguous_from_stage:]:
            stage.to(memory_format=torch.contiguous_format)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, H, W), e.g. (B, 6, 100, 50)
        x = self.stem(x)  # (B, 64, H/4, W/4), e.g. (B, 64, 25, 13)
        for index, stage in enumerate(self.stages):  # to (B, 512, H/32, W/32), e.g. (B, 512, 4, 2)
            if index == self.contiguous_from_stage:
                x = x.contiguous()
            x = stage(x)
        return self.pool(x).flatten(1)  # (B, 512)


SMALL_CNN_STEMS = ("conv3x3", "patch4")


def patch4(in_channels: int, out_channels: int) -> nn.Conv2d:
    """4x4 stride-4 patchify conv; (H, W) -> (ceil(H / 4), ceil(W / 4)) for H, W = 2 mod 4 (100 x 50 -> 25 x 13)."""
    return nn.Conv2d(in_channels, out_channels, kernel_size=4, stride=4, padding=(0, 1), bias=False)


class SmallCNN(nn.Module):
    """CPU-friendly encoder: a stem, then [conv3x3 stride 2, BN, ReLU] per further channel count, global average pool."""

    def __init__(self, in_channels: int = 6, channels: tuple[int, ...] = (16, 32, 64, 64), stem: str = "conv3x3"):
        super().__init__()
        if stem not in SMALL_CNN_STEMS:
            raise ValueError(f"unknown SmallCNN stem {stem!r}; allowed: {', '.join(SMALL_CNN_STEMS)}")
        layers = []
        previous = in_channels
        for index, out_channels in enumerate(channels):
            conv = patch4(previous, out_channels) if index == 0 and stem == "patch4" else conv3x3(previous, out_channels, 2)
            layers += [conv, nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True)]
            previous = out_channels
        self.layers = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = previous

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, H, W)
        x = self.layers(x)  # (B, channels[-1], H / 2^n, W / 2^n)
        return self.pool(x).flatten(1)  # (B, channels[-1])


def make_image_encoder(name: str, in_channels: int = 6, cnn_channels: tuple[int, ...] = (16, 32, 64, 64),
                       cnn_stem: str = "conv3x3") -> nn.Module:
    """Build an encoder by name; the result has an `out_dim` attribute."""
    if name == "resnet18":
        return ResNet18(in_channels)
    if name == "small_cnn":
        return SmallCNN(in_channels, tuple(cnn_channels), cnn_stem)
    raise ValueError(f"unknown image encoder {name!r}; allowed: {', '.join(IMAGE_ENCODERS)}")
