"""The torch -> numpy boundary, in one place.

Renders, maps and features live on whatever device their model or renderer uses (the CPU, or
CUDA with ``cuda_ad_rgb``); ``tensor.numpy()`` works only for CPU tensors without gradient.
Every conversion goes through :func:`to_numpy`, which detaches and copies to the host first.
"""

from __future__ import annotations

import numpy as np

__all__ = ["to_numpy"]


def to_numpy(x, dtype=np.float32) -> np.ndarray:
    """``x`` (a torch tensor on any device, or anything ``np.asarray`` takes) as a host numpy
    array of ``dtype`` (None keeps the tensor's own type)."""
    if hasattr(x, "detach"):
        x = x.detach()
        if str(x.dtype) == "torch.bfloat16":  # numpy has no bfloat16
            x = x.float()
        x = x.cpu().numpy()
    return np.asarray(x) if dtype is None else np.asarray(x, dtype)
