"""The learnable camera encoder rho of PGSD.

Two linear layers map the camera extrinsics to a vector added to eps_phi's UNet time
embedding (through diffusers' ``class_embedding`` hook, as threestudio's VSD does). A rho that
is trained starts with its output layer at zero, so at initialisation eps_phi is exactly the
model it wraps; a frozen one (the paper's "w/o rho updated" ablation) keeps torch's default
initialisation of both layers, as threestudio's camera embedding starts, and stays there: a
zero rho that is never trained would be no rho at all.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class CameraEncoder(nn.Module):
    """rho: (B, in_dim) camera features -> (B, out_dim) time-embedding offsets.

    ``zero_output``: the output layer starts at zero (rho to be trained); False keeps torch's
    default initialisation (a random, non-zero rho, for the frozen ablation)."""

    def __init__(self, out_dim: int, hidden: int = 0, in_dim: int = 16, zero_output: bool = True):
        super().__init__()
        hidden = hidden or out_dim
        self.fc1 = nn.Linear(in_dim, hidden)
        self.act = nn.SiLU()
        self.fc2 = nn.Linear(hidden, out_dim)
        if zero_output:  # eps_phi begins as the unconditioned model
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
