"""The network a policy runs: the trained model with every BatchNorm folded into the convolution before it.

In eval mode a BatchNorm is an affine map per channel, so conv -> BN equals one conv with scaled weights and
a bias (torch.nn.utils.fusion.fuse_conv_bn_eval). Folding removes one pass over every feature map per layer
(a few per cent of a decision; `hwysim bench` key eval_policy_decisions_per_s_small). The outputs
agree with the unfolded model to float32 rounding (~1e-7), and every rollout of a policy uses the folded
network, so evaluation and `hwysim record` stay bit-identical to each other.
"""
from __future__ import annotations

import copy

import torch.nn as nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from planner.resnet import BasicBlock


def _has_batch_norm(model: nn.Module) -> bool:
    return any(isinstance(m, nn.BatchNorm2d) for m in model.modules())


def _fold_sequential(seq: nn.Sequential) -> None:
    names = list(seq._modules)
    for first, second in zip(names, names[1:]):
        conv, norm = seq._modules[first], seq._modules[second]
        if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
            seq._modules[first] = fuse_conv_bn_eval(conv, norm)
            seq._modules[second] = nn.Identity()


def _fold_basic_block(block: BasicBlock) -> None:
    block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), nn.Identity()
    block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), nn.Identity()


def inference_network(model: nn.Module) -> nn.Module:
    """`model` in eval mode if it has no BatchNorm; else an eval-mode copy with conv -> BN pairs folded.

    The model itself is never changed. Folded pairs: consecutive Conv2d, BatchNorm2d in an nn.Sequential
    (SmallCNN, the ResNet stem and its downsample paths) and the two pairs of every ResNet BasicBlock.
    """
    model.eval()
    if not _has_batch_norm(model):
        return model
    folded = copy.deepcopy(model)
    for module in list(folded.modules()):
        if isinstance(module, nn.Sequential):
            _fold_sequential(module)
        elif isinstance(module, BasicBlock):
            _fold_basic_block(module)
    left = [name for name, m in folded.named_modules() if isinstance(m, nn.BatchNorm2d)]
    if left:
        raise ValueError(f"BatchNorm2d layers not preceded by a foldable Conv2d: {', '.join(left)}")
    return folded
