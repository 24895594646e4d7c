"""Low-rank adapters on a UNet's attention projections, for the ``keep_lora`` ablation.

The adapters hang off forward hooks instead of replacing modules: the wrapped UNet keeps its
state dict and parameters untouched (the frozen-model checks compare them bit for bit), and
the adapter can be switched off for calls that must see the plain model.
"""

from __future__ import annotations

import math

import torch
from torch import nn

TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


class LoRA(nn.Module):
    """Rank-``rank`` adapters ``W x + up(down(x))`` on every attention projection of ``unet``."""

    def __init__(self, unet: nn.Module, rank: int = 4):
        super().__init__()
        self.enabled = False
        self.adapters = nn.ModuleDict()
        self._handles = []
        for name, module in unet.named_modules():
            if not isinstance(module, nn.Linear) or not any(name.endswith(t) for t in TARGETS):
                continue
            key = name.replace(".", "_")
            down = nn.Linear(module.in_features, rank, bias=False)
            up = nn.Linear(rank, module.out_features, bias=False)
            nn.init.kaiming_uniform_(down.weight, a=math.sqrt(5))
            nn.init.zeros_(up.weight)  # the adapted model starts as the plain one
            pair = nn.Sequential(down, up)
            p = next(module.parameters())
            pair.to(device=p.device, dtype=torch.float32)
            self.adapters[key] = pair
            self._handles.append(module.register_forward_hook(self._hook(pair)))
        if not self.adapters:
            raise ValueError("the UNet has no attention projections to adapt")

    def _hook(self, pair):
        def hook(module, inputs, output):
            if not self.enabled:
                return output
            x = inputs[0]
            return output + pair(x.float()).to(output.dtype)

        return hook

    def remove(self) -> None:
        """Detach the hooks from the UNet."""
        for h in self._handles:
            h.remove()
        self._handles = []
