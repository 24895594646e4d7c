"""What the optimisation loops ask of a texture parameterisation.

The :class:`~mitexture.pipeline.trainer.Trainer`, ``fit``, ``transfer`` and the result
reader never look at what a texture is made of: they ask it (:class:`Texture`) for its
optimiser, its moving average, its maps and its state. A new parameterisation implements
this protocol (a torch one gets most of it from :class:`TorchTexture`) and is registered
with :func:`mitexture.texture.register_texture`; nothing else changes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Protocol

if TYPE_CHECKING:
    import numpy as np


class Texture(Protocol):
    """A texture parameterisation: albedo, roughness and metallic maps from parameters."""

    backend: Literal["torch", "drjit"]
    """The side of the bridge :meth:`maps` lives on: ``torch`` (tensors with torch's
    autograd; ``transfer``'s loss is in torch, ``fit``'s Dr.Jit step brings them across
    with ``dr.wrap`` and its ``dr.backward`` reaches the parameters) or ``drjit``
    (``mi.TensorXf`` AD leaves for ``Renderer.render_drjit``, a loss in Dr.Jit followed by
    the texture's ``backward()``, which carries their gradients to its parameters)."""

    res: int
    """The resolution of the written maps (texels, square)."""

    def maps(self) -> dict:
        """The differentiable maps {'albedo': (H, W, 3), 'roughness': (H, W, 1),
        'metallic': (H, W, 1)} a step renders with."""
        ...

    def bake(self, res: int | None = None) -> dict[str, np.ndarray]:
        """The maps as float32 numpy arrays at ``res`` (default: :attr:`res`), the result."""
        ...

    def make_optimizer(self, optim, hashgrid=None):
        """Adam over the parameters (``optim``: an OptimBase section, ``hashgrid``: the
        hash-grid section). Its ``param_groups`` each carry a ``base_lr`` the Trainer's
        schedule scales; ``zero_grad(set_to_none=True)``, ``step()``, ``state_dict()`` and
        ``load_state_dict()`` as a torch optimiser's."""
        ...

    def make_average(self, decay: float):
        """The moving average of the parameters (``update(texture)``, ``copy_to(texture)``,
        ``reset(texture)``, ``state_dict()``, ``load_state_dict()``, as
        :class:`~mitexture.pipeline.trainer.ParamEMA`)."""
        ...

    def init_albedo(self, rgb_linear) -> None:
        """Start the albedo at one linear colour (where the parameterisation can; call before
        its optimiser and average are made)."""
        ...

    def parameters_finite(self) -> bool:
        """Whether every parameter is finite (checked before a checkpoint is kept)."""
        ...

    def state_dict(self) -> dict:
        """The parameters, as tensors and plain data (a checkpoint's ``texture``)."""
        ...

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict`'s output (RuntimeError on a layout that does not match)."""
        ...

    def metrics(self) -> dict:
        """What ``fit``'s metrics.json records about the parameterisation."""
        ...


def torch_adam(groups: list[dict]):
    """Adam (betas 0.9, 0.99) over torch parameter groups; the fused kernel where the build
    has one (~5x faster on big maps)."""
    import torch

    try:
        return torch.optim.Adam(groups, betas=(0.9, 0.99), fused=True)
    except (RuntimeError, TypeError):  # devices/builds without a fused Adam
        return torch.optim.Adam(groups, betas=(0.9, 0.99))


class TorchTexture:
    """The protocol's defaults for a ``torch.nn.Module`` texture: one Adam group over every
    parameter at ``optim.lr`` (override :meth:`param_groups` for rates of its own),
    :class:`~mitexture.pipeline.trainer.ParamEMA`, the module's own state dict, and an
    albedo that does not start at a colour."""

    backend = "torch"

    def param_groups(self, optim, hashgrid=None) -> list[dict]:
        """Adam's groups, each with the ``base_lr`` the schedule scales."""
        return [{"params": list(self.parameters()), "lr": optim.lr, "base_lr": optim.lr}]

    def make_optimizer(self, optim, hashgrid=None):
        """Adam over :meth:`param_groups`."""
        return torch_adam(self.param_groups(optim, hashgrid))

    def make_average(self, decay: float):
        """:class:`~mitexture.pipeline.trainer.ParamEMA` of the parameters."""
        from ..pipeline.trainer import ParamEMA

        return ParamEMA(self, decay)

    def init_albedo(self, rgb_linear) -> None:
        """Nothing by default: the parameterisation starts at ``texture.init_albedo``."""

    def parameters_finite(self) -> bool:
        """Whether every parameter is finite (checked before a checkpoint is kept)."""
        import torch

        with torch.no_grad():
            return all(bool(torch.isfinite(p).all()) for p in self.parameters())

    def metrics(self) -> dict:
        """``detail_skip`` 0: no finer levels are left out."""
        return {"detail_skip": 0}
