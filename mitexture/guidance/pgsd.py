"""Personalised geometry-aware score distillation (PGSD) and its ablations.

One step, given a differentiable render ``x`` (sRGB over white) and its geometry condition
``k`` (normal or depth map):

    z = E(x)                                   VAE encoder, with gradient
    z_t = sqrt(ab_t) z + sqrt(1 - ab_t) eps    t ~ U[t_min, t_max(step)]
    g = w(t) (eps_psi(z_t; y, k, t) - eps_phi(z_t; y, k, t, rho(c)))
    loss = 0.5 || z - sg(z - g) ||^2           so that d loss / d z = g

eps_psi is the personalised (DreamBooth) UNet, eps_phi the ORIGINAL UNet plus the camera
encoder rho (no LoRA: the paper's choice); both see the same ControlNet. rho is trained with
the ordinary denoising loss on the renders (``update_phi``). SDS replaces eps_phi by the noise;
the other ablations swap eps_phi's UNet, add a LoRA to it, or freeze rho (a random one).

Classifier-free guidance: ``cfg`` guides eps_psi, ``cfg_phi`` (1 by default, one conditional
pass, as ProlificDreamer's VSD) eps_phi. An unconditional pass sees the empty prompt and no
camera: rho adds nothing to it.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..config import GuidanceConfig
from ..errors import MitextureError
from .camera_encoder import CameraEncoder
from .lora import LoRA
from .prompts import VIEWS, view_prompt
from .seed import seeded


@dataclass
class StepInfo:
    """What one guidance step did (for logs and metrics)."""

    t: int
    """The diffusion timestep used."""
    grad_norm: float
    """L2 norm of the latent gradient g (after ``guidance.grad_clip``); not finite (NaN or
    inf) when g is not: then :class:`NonFiniteGradient` carries this record."""
    loss_phi: float = float("nan")
    """rho's (and the LoRA's) denoising loss, when they were updated."""


class NonFiniteGradient(MitextureError):
    """A step's PGSD gradient is not finite: a NaN texel in the render (NaN latents) or a
    diverged eps_phi. :meth:`PGSD.loss` raises it before any gradient leaves it, so nothing
    non-finite reaches the texture or the optimiser; the message is one line for the user,
    ``info`` the step's :class:`StepInfo` (its ``grad_norm`` not finite), ``step`` the step."""

    def __init__(self, message: str, info: StepInfo, step: int):
        super().__init__(message)
        self.info = info
        self.step = step


class PGSD:
    """The PGSD gradient and the online training of eps_phi's camera encoder.

    ``models``: a loaded :class:`~mitexture.guidance.models.DiffusionModels` (its ``unet`` is
    the base model); ``unet_psi``: the personalised UNet. Only rho and the LoRA (when enabled)
    are trainable; every diffusion model stays frozen.
    """

    def __init__(
        self,
        models,
        unet_psi,
        cfg: GuidanceConfig,
        prompt: str,
        *,
        controlnet_scale: float = 1.0,
        seed: int = 0,
    ):
        from .models import encode_prompts

        self.models = models
        self.cfg = cfg
        self.device = models.device
        self.dtype = models.dtype
        self.unet_psi = unet_psi
        if cfg.phi == "copy":  # a trainable copy of eps_psi, fine-tuned on the renders
            import copy

            self.unet_phi = copy.deepcopy(unet_psi).requires_grad_(cfg.mode == "vsd")
        else:
            self.unet_phi = unet_psi if cfg.phi == "personalized" else models.unet
        self.controlnet = models.controlnet
        self.controlnet_scale = float(controlnet_scale)
        self.scheduler = models.scheduler
        self.num_train_timesteps = int(self.scheduler.config.num_train_timesteps)
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.prediction_type = self.scheduler.config.prediction_type
        self.encode_res = int(cfg.encode_res or models.image_size)

        self.rho = None
        self.lora = None
        with seeded(seed):  # rho's and the LoRA's initial weights, the caller's RNG untouched
            if cfg.mode == "vsd" and cfg.camera_encoder != "none":
                # trained: from a zero output (eps_phi starts as its UNet); frozen: a random
                # rho that stays as initialised (a zero one would be no rho at all)
                train = cfg.camera_encoder == "train"
                self.rho = CameraEncoder(
                    models.time_embed_dim, cfg.camera_hidden, zero_output=train
                ).to(self.device)
                self.rho.requires_grad_(train)
            if cfg.mode == "vsd" and cfg.lora:
                self.lora = LoRA(self.unet_phi, cfg.lora_rank)
        groups = []
        if self.rho is not None and cfg.camera_encoder == "train":
            groups.append({"params": list(self.rho.parameters()), "lr": cfg.camera_lr})
        if self.lora is not None:
            groups.append({"params": list(self.lora.parameters()), "lr": cfg.camera_lr})
        if cfg.phi == "copy" and cfg.mode == "vsd":
            groups.append({"params": list(self.unet_phi.parameters()), "lr": cfg.phi_lr})
        self.phi_params = [p for g in groups for p in g["params"]]
        self.phi_optimizer = torch.optim.AdamW(groups, weight_decay=0.0) if groups else None

        # text embeddings, once: one per view suffix, plus the unconditional prompt
        keys = list(VIEWS) if cfg.view_prompts else ["plain"]
        texts = [view_prompt(prompt, v) if cfg.view_prompts else prompt for v in keys]
        emb = encode_prompts(models, texts + [cfg.negative_prompt])
        self.text = {k: emb[i : i + 1] for i, k in enumerate(keys)}
        self.uncond = emb[-1:]

    # -- state ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """rho, the LoRA, a trained eps_phi copy and their optimiser (for resuming)."""
        return {
            "rho": self.rho.state_dict() if self.rho is not None else None,
            "lora": self.lora.state_dict() if self.lora is not None else None,
            "phi": self.unet_phi.state_dict() if self.cfg.phi == "copy" else None,
            "optimizer": self.phi_optimizer.state_dict() if self.phi_optimizer else None,
        }

    def load_state_dict(self, state: dict) -> None:
        if self.rho is not None and state.get("rho") is not None:
            self.rho.load_state_dict(state["rho"])
        if self.lora is not None and state.get("lora") is not None:
            self.lora.load_state_dict(state["lora"])
        if self.cfg.phi == "copy" and state.get("phi") is not None:
            self.unet_phi.load_state_dict(state["phi"])
        if self.phi_optimizer is not None and state.get("optimizer") is not None:
            self.phi_optimizer.load_state_dict(state["optimizer"])

    # -- pieces -----------------------------------------------------------------------------
    def text_for(self, view: str) -> torch.Tensor:
        return self.text[view] if self.cfg.view_prompts else self.text["plain"]

    def t_range(self, step: int, steps: int) -> tuple[int, int]:
        """Integer timestep bounds at ``step``; the upper one anneals linearly to
        ``t_max_final`` when that is set."""
        c = self.cfg
        hi = c.t_max
        if c.t_max_final:
            hi = c.t_max + (c.t_max_final - c.t_max) * min(1.0, step / max(1, steps - 1))
        n = self.num_train_timesteps
        lo_i = int(round(c.t_min * n))
        hi_i = max(lo_i + 1, min(n - 1, int(round(hi * n))))
        return lo_i, hi_i

    def weight(self, t: torch.Tensor) -> torch.Tensor:
        ab = self.alphas_cumprod[t]
        if self.cfg.weighting == "1-alpha_bar":
            return 1.0 - ab
        if self.cfg.weighting == "sqrt-alpha_bar-1-alpha_bar":
            return ab.sqrt() * (1.0 - ab)
        return torch.ones_like(ab)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) sRGB in [0, 1] -> scaled latents, differentiable."""
        from .models import latent_dist_encode

        x = image.to(self.device, torch.float32)
        if x.shape[-1] != self.encode_res or x.shape[-2] != self.encode_res:
            x = F.interpolate(
                x, (self.encode_res, self.encode_res), mode="bilinear", antialias=True
            )
        x = x.to(self.dtype)
        if self.models.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return latent_dist_encode(self.models.vae, x * 2.0 - 1.0).float()

    def condition_image(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> the ControlNet's input at the encode resolution."""
        c = cond.to(self.device, torch.float32)
        if c.shape[-1] != self.encode_res:
            c = F.interpolate(
                c, (self.encode_res, self.encode_res), mode="bilinear", antialias=True
            )
        return c.to(self.dtype)

    @contextlib.contextmanager
    def _phi_mode(self, unet, camera: torch.Tensor | None, active: bool, keep=None):
        """eps_phi's extras on ``unet`` for the duration of a call: rho as the UNet's
        ``class_embedding`` and the LoRA switched on; both removed afterwards so that the
        same UNet object can also serve as eps_psi (the personalised-phi ablation).
        ``keep``: (B,) 1 for the rows that see the camera, 0 for those that do not (an
        unconditional half); None = every row."""
        if not active:
            yield
            return
        use_rho = self.rho is not None and camera is not None
        previous = getattr(unet, "class_embedding", None)
        if use_rho:
            if previous is not None:
                raise ValueError("this UNet already has a class embedding; rho cannot hook in")
            unet.class_embedding = self.rho if keep is None else _RowMasked(self.rho, keep)
        if self.lora is not None:
            self.lora.enabled = True
        try:
            yield
        finally:
            if use_rho:
                unet.class_embedding = previous
            if self.lora is not None:
                self.lora.enabled = False

    def _batch(self, z_t, t, view, cond, two: bool):
        """The conditional batch, with the unconditional one appended when ``two``."""
        b = z_t.shape[0]
        text = self.text_for(view).expand(b, -1, -1)
        if not two:
            return z_t, t, text, cond
        return (
            torch.cat([z_t, z_t]),
            torch.cat([t, t]),
            torch.cat([text, self.uncond.expand(b, -1, -1)]),
            None if cond is None else torch.cat([cond, cond]),
        )

    def residuals(self, z_t, t, view, cond, two: bool = False):
        """The ControlNet's residuals for (z_t, t, prompt, condition), or None without one.

        They do not depend on which UNet consumes them, so eps_psi and eps_phi share one
        ControlNet pass per step."""
        if self.controlnet is None or cond is None:
            return None
        z, tt, text, c = self._batch(z_t, t, view, cond, two)
        down, mid = self.controlnet(
            z.to(self.dtype),
            tt,
            encoder_hidden_states=text,
            controlnet_cond=c,
            conditioning_scale=self.controlnet_scale,
            return_dict=False,
        )
        return list(down), mid

    def _unet(
        self, unet, z_t, t, text, cond, camera=None, phi: bool = False, residuals=None, keep=None
    ) -> torch.Tensor:
        """One (batched) noise prediction as epsilon, with the ControlNet's residuals
        (computed here unless given, else their first B rows); ``phi``: as eps_phi (rho fed
        ``camera`` in the rows ``keep`` marks, the LoRA on)."""
        z = z_t.to(self.dtype)
        b = z.shape[0]
        if residuals is None and self.controlnet is not None and cond is not None:
            down, mid = self.controlnet(
                z,
                t,
                encoder_hidden_states=text,
                controlnet_cond=cond,
                conditioning_scale=self.controlnet_scale,
                return_dict=False,
            )
            residuals = (list(down), mid)
        kwargs = {}
        if residuals is not None:
            down, mid = residuals
            kwargs = {
                "down_block_additional_residuals": [d[:b] for d in down],
                "mid_block_additional_residual": mid[:b],
            }
        labels = camera if (phi and self.rho is not None) else None
        with self._phi_mode(unet, labels, phi, keep):
            out = unet(
                z, t, encoder_hidden_states=text, class_labels=labels, return_dict=False, **kwargs
            )[0].float()
        if self.prediction_type == "v_prediction":  # eps = sqrt(ab) v + sqrt(1 - ab) z_t
            ab = self.alphas_cumprod[t].view(-1, 1, 1, 1)
            out = ab.sqrt() * out + (1 - ab).sqrt() * z_t.float()
        elif self.prediction_type != "epsilon":
            raise ValueError(f"unsupported prediction type {self.prediction_type!r}")
        return out

    def predict(
        self,
        unet,
        z_t,
        t,
        view,
        cond,
        scale: float,
        camera=None,
        phi: bool = False,
        residuals=None,
    ) -> torch.Tensor:
        """Guided epsilon: one conditional pass at scale 1, otherwise cond + uncond batched
        (the unconditional half without the camera: rho adds nothing to it). ``residuals``
        from :meth:`residuals` (the conditional half is used at scale 1)."""
        two = scale != 1.0
        z, tt, text, c = self._batch(z_t, t, view, cond, two)
        cam, keep = camera, None
        if two and camera is not None:
            cam = torch.cat([camera, camera])
            keep = torch.cat([torch.ones(len(camera)), torch.zeros(len(camera))])
        out = self._unet(unet, z, tt, text, c, cam, phi, residuals, keep)
        if not two:
            return out
        e_c, e_u = out.chunk(2)
        return e_u + scale * (e_c - e_u)

    def add_noise(self, z, noise, t):
        ab = self.alphas_cumprod[t].view(-1, 1, 1, 1)
        return ab.sqrt() * z + (1 - ab).sqrt() * noise

    # -- the two updates --------------------------------------------------------------------
    def loss(
        self,
        latents: torch.Tensor,
        cond: torch.Tensor | None,
        camera: torch.Tensor | None,
        view: str,
        step: int,
        steps: int,
        generator: torch.Generator,
        timings: dict | None = None,
    ) -> tuple[torch.Tensor, StepInfo]:
        """The surrogate loss whose gradient w.r.t. ``latents`` is the PGSD gradient, and the
        step's :class:`StepInfo`. Raises :class:`NonFiniteGradient` when that gradient is not
        finite (before anything is handed on: no backward pass can spread it)."""
        import time

        c = self.cfg
        b = latents.shape[0]
        lo, hi = self.t_range(step, steps)
        t = torch.randint(lo, hi + 1, (b,), generator=generator).to(self.device)
        noise = torch.randn(latents.shape, generator=generator).to(self.device)
        phi_scale = c.cfg_phi
        two = c.cfg != 1.0 or (c.mode == "vsd" and phi_scale != 1.0)
        with torch.no_grad():
            z_t = self.add_noise(latents.detach(), noise, t)
            tc = time.perf_counter()
            res = self.residuals(z_t, t, view, cond, two)
            t0 = time.perf_counter()
            eps_psi = self.predict(self.unet_psi, z_t, t, view, cond, c.cfg, residuals=res)
            t1 = time.perf_counter()
            if c.mode == "vsd":
                eps_phi = self.predict(
                    self.unet_phi, z_t, t, view, cond, phi_scale, camera, phi=True, residuals=res
                )
            else:
                eps_phi = noise
            t2 = time.perf_counter()
            g = self.weight(t).view(-1, 1, 1, 1) * (eps_psi - eps_phi)
        if timings is not None:
            timings["controlnet"] = timings.get("controlnet", 0.0) + (t0 - tc)
            timings["eps_psi"] = timings.get("eps_psi", 0.0) + (t1 - t0)
            timings["eps_phi"] = timings.get("eps_phi", 0.0) + (t2 - t1)
        if not bool(torch.isfinite(g).all()):  # checked on the raw g: a clamp hides an inf
            raise _non_finite_error(g, latents, int(t[0]), step)
        if c.grad_clip > 0:
            g = g.clamp(-c.grad_clip, c.grad_clip)
        target = (latents - g).detach()
        loss = 0.5 * F.mse_loss(latents, target, reduction="sum") / b
        return loss, StepInfo(t=int(t[0]), grad_norm=float(g.norm()))

    def update_phi(
        self,
        latents: torch.Tensor,
        cond: torch.Tensor | None,
        camera: torch.Tensor | None,
        view: str,
        generator: torch.Generator,
    ) -> float:
        """Train rho (and the LoRA) with the denoising loss on the render's latents; returns
        the mean loss (NaN when there is nothing to train)."""
        if self.phi_optimizer is None:
            return float("nan")
        c = self.cfg
        n = self.num_train_timesteps
        z0 = latents.detach()
        b0, k = z0.shape[0], c.phi_patches
        if 0 < k < b0:  # the crops are random: the first k are a random sample of them

            def rows(x):
                return x[:k] if x is not None and x.shape[0] == b0 else x

            z0, cond, camera = z0[:k], rows(cond), rows(camera)
        b = z0.shape[0]
        losses = []
        for _ in range(c.phi_updates):
            # the whole range, not the annealed one: rho must model every noise level
            t = torch.randint(int(c.t_min * n), int(c.t_max * n), (b,), generator=generator)
            t = t.to(self.device)
            noise = torch.randn(z0.shape, generator=generator).to(self.device)
            z_t = self.add_noise(z0, noise, t)
            text = self.text_for(view).expand(b, -1, -1)
            pred = self._unet(self.unet_phi, z_t, t, text, cond, camera, phi=True)
            loss = F.mse_loss(pred, noise)
            self.phi_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.phi_optimizer.step()
            losses.append(float(loss.detach()))
        return float(np.mean(losses))


class _RowMasked(torch.nn.Module):
    """rho for a batch in which only the rows ``keep`` marks see the camera: the others (an
    unconditional half) get no offset, whatever rho's biases give for any input."""

    def __init__(self, rho, keep: torch.Tensor):
        super().__init__()
        self.rho = rho
        self.keep = keep

    def forward(self, cams: torch.Tensor) -> torch.Tensor:
        out = self.rho(cams)
        return out * self.keep.to(out.device, out.dtype)[:, None]


def _non_finite_error(g: torch.Tensor, latents: torch.Tensor, t: int, step: int):
    """The :class:`NonFiniteGradient` for the non-finite PGSD gradient ``g`` of ``step``."""
    bad = int((~torch.isfinite(g)).sum())
    cause = (
        "the render's latents are not finite (a NaN or inf texel?)"
        if not bool(torch.isfinite(latents.detach()).all())
        else "the denoisers' predictions are not finite"
    )
    return NonFiniteGradient(
        f"distillation diverged at step {step}: the PGSD gradient is not finite "
        f"({bad} of {g.numel()} entries, t={t}): {cause}",
        StepInfo(t=t, grad_norm=float(g.norm())),  # NaN or inf, as g is
        step,
    )


def srgb_over_white(rgba: torch.Tensor) -> torch.Tensor:
    """(H, W, 4) premultiplied linear render -> (1, 3, H, W) sRGB over white, differentiable
    (docs/conventions.md: un-premultiply, clip, sRGB-encode, composite with alpha)."""
    from ..assets.images import linear_to_srgb_torch

    a = rgba[..., 3:4].clamp(0.0, 1.0)
    rgb = (rgba[..., :3] / a.clamp(min=1e-4)).clamp(0.0, 1.0)
    out = linear_to_srgb_torch(rgb) * a + (1.0 - a)
    return out.permute(2, 0, 1).unsqueeze(0)


def depth_condition(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) depth + coverage -> (H, W, 3) ControlNet-depth image: inverse depth normalised
    to [0, 1] over the foreground (near = bright, as MiDaS), background black."""
    fg = mask > 0.5
    out = np.zeros(depth.shape, np.float32)
    if fg.any():
        disp = np.where(fg, 1.0 / np.maximum(depth, 1e-6), 0.0)
        lo, hi = disp[fg].min(), disp[fg].max()
        out = np.where(fg, 0.1 + 0.9 * (disp - lo) / max(hi - lo, 1e-8), 0.0) * mask
    return np.repeat(out[..., None], 3, axis=2).astype(np.float32)
