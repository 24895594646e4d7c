"""The learnable camera encoder rho of PGSD.

Two linear layers map the camera extrinsics to a vector added to eps_phi's UNet time
embedding (through diffusers' ``class_embedding`` hook, as threestudio's VSD does). The output
layer starts at zero, so at initialisation eps_phi is exactly the model it wraps.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class CameraEncoder(nn.Module):
    """rho: (B, in_dim) camera features -> (B, out_dim) time-embedding offsets."""

    def __init__(self, out_dim: int, hidden: int = 0, in_dim: int = 16):
        super().__init__()
        hidden = hidden or out_dim
        self.fc1 = nn.Linear(in_dim, hidden)
        self.act = nn.SiLU()
        self.fc2 = nn.Linear(hidden, out_dim)
        # zero output at the start: eps_phi begins as the unconditioned model
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, cams: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(cams)))


def camera_features(to_world: np.ndarray, center, radius: float) -> np.ndarray:
    """The 16 numbers rho sees: the camera-to-world matrix in the mesh's normalised frame
    (centred on its bounding sphere, in radii), so the encoding does not depend on the
    mesh's own units."""
    m = np.array(to_world, np.float64, copy=True)
    m[:3, 3] = (m[:3, 3] - np.asarray(center, np.float64)) / float(radius)
    return m.reshape(16).astype(np.float32)
