"""Inference-time rewrites of the network that keep its outputs (up to float rounding)
but cost less: BatchNorm folded into the preceding convolution or linear layer."""

from __future__ import annotations

import copy

import torch
from torch import nn

_FOLDABLE = (nn.Conv2d, nn.Linear)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d)


def _fold_pair(layer: nn.Conv2d | nn.Linear, norm: nn.modules.batchnorm._BatchNorm) -> None:
    """Fold an affine-free eval BatchNorm into ``layer`` in place."""
    scale = torch.rsqrt(norm.running_var + norm.eps)
    shape = (-1,) + (1,) * (layer.weight.dim() - 1)
    bias = layer.bias.detach() if layer.bias is not None else torch.zeros_like(scale)
    if norm.affine:
        raise ValueError("only affine-free BatchNorm is folded")
    layer.weight = nn.Parameter(layer.weight.detach() * scale.view(shape), requires_grad=False)
    layer.bias = nn.Parameter((bias - norm.running_mean) * scale, requires_grad=False)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` in eval mode where each (conv|linear) -> BatchNorm pair inside a
    ``nn.Sequential`` becomes one layer with a bias and the BatchNorm an ``nn.Identity``."""
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for first, second in zip(names, names[1:]):
            layer, norm = module._modules[first], module._modules[second]
            if isinstance(layer, _FOLDABLE) and isinstance(norm, _NORMS):
                _fold_pair(layer, norm)
                module._modules[second] = nn.Identity()
    return folded
