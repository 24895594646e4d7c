"""The torch <-> Mitsuba bridge: one differentiable render function for every loop.

``Renderer.render(maps, camera, spp, seed)`` takes the texture maps as torch tensors and
returns a linear RGBA image as a torch tensor; gradients flow back into the maps through
``dr.wrap`` (zero-copy on CPU). Camera and envmap changes update scene parameters in place,
so the scene is built once and Dr.Jit's kernels are reused.
"""

from __future__ import annotations

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError
from ..material import BSDF_PARAM, CHANNELS, MAPS
from . import init
from .camera import Camera
from .scene import (
    build_scene,
    pad_envmap,
    rotation_y,
    to_scene,
    unit_frame,
)


class Renderer:
    """A textured mesh under an envmap, rendered from any camera with gradients to the maps."""

    def __init__(
        self,
        mesh: MeshData,
        envmap: np.ndarray,
        *,
        texture_res: int | tuple[int, int] = 1024,
        envmap_scale: float = 1.0,
        envmap_rotation_deg: float = 0.0,
        max_depth: int = 2,
        variant: str = "llvm_ad_rgb",
        threads: int = 0,
        rfilter: str = "box",
        sampler: str = "independent",
    ):
        self.mi = mi = init(variant, threads)
        import drjit as dr

        self.dr = dr
        self.variant = variant
        self.device = "cuda" if variant.startswith("cuda") else "cpu"
        self.mesh = mesh
        th, tw = (texture_res, texture_res) if isinstance(texture_res, int) else texture_res
        init_maps = {k: np.full((th, tw, CHANNELS[k]), 0.5, np.float32) for k in MAPS}
        # the scene lives in the mesh's unit frame; cameras are mapped into it
        self.frame = unit_frame(mesh)
        self.scene = build_scene(
            mi,
            mesh,
            init_maps,
            envmap,
            envmap_scale=envmap_scale,
            envmap_rotation_deg=envmap_rotation_deg,
            max_depth=max_depth,
            rfilter=rfilter,
            sampler=sampler,
            frame=self.frame,
        )
        self.params = mi.traverse(self.scene)
        self._keys = {}
        for k in MAPS:
            hits = [p for p in self.params.keys() if p.endswith(f"{BSDF_PARAM[k]}.data")]
            if len(hits) != 1:
                raise RuntimeError(f"expected one texture parameter for {k}, found {hits}")
            self._keys[k] = hits[0]
        # opaque from the start: a literal scale is baked into the kernels, so every new value
        # given to set_envmap would recompile them (~1 s each)
        self.params["emitter.scale"] = dr.opaque(mi.Float, float(envmap_scale))
        self.params.update()
        self._camera: Camera | None = None
        self._aov_integrator = None
        self._render_fn = self._make_render_fn()

    # -- scene state --------------------------------------------------------------------------
    def set_envmap(
        self,
        envmap: np.ndarray | None = None,
        scale: float | None = None,
        rotation_deg: float | None = None,
    ) -> None:
        """Swap the envmap image, its scale or its rotation about +Y, without a rebuild."""
        mi, p = self.mi, self.params
        if envmap is not None:
            env = np.asarray(envmap, np.float32)
            if env.ndim != 3 or env.shape[2] != 3:
                raise MitextureError(f"envmap must be (H, W, 3), got {env.shape}")
            p["emitter.data"] = mi.TensorXf(pad_envmap(env))
        if scale is not None:
            p["emitter.scale"] = self.dr.opaque(mi.Float, float(scale))
        if rotation_deg is not None:
            p["emitter.to_world"] = mi.AffineTransform4f(rotation_y(rotation_deg))
        p.update()

    def set_camera(self, camera: Camera) -> None:
        """Point the scene's sensor at ``camera`` (a new image size compiles new kernels once)."""
        mi, p = self.mi, self.params
        if self._camera is camera:
            return
        p["sensor.to_world"] = mi.AffineTransform4f(to_scene(camera.to_world, self.frame))
        p["sensor.x_fov"] = float(camera.fov_x_deg)
        if self._camera is None or (self._camera.width, self._camera.height) != (
            camera.width,
            camera.height,
        ):
            p["sensor.film.size"] = mi.ScalarVector2u(int(camera.width), int(camera.height))
        p.update()
        self._camera = camera

    # -- rendering ------------------------------------------------------------------------------
    def _render_dr(self, albedo, roughness, metallic, spp, seed, spp_grad=0):
        """mi.render with the three maps (Dr.Jit tensors) put in the scene (``spp_grad``:
        samples of the adjoint pass, 0 = spp)."""
        params, keys = self.params, self._keys
        params[keys["albedo"]] = albedo
        params[keys["roughness"]] = roughness
        params[keys["metallic"]] = metallic
        params.update()
        # primal and adjoint passes draw different samples (an unbiased gradient of a loss
        # that is not linear in the image)
        return self.mi.render(
            self.scene,
            params,
            spp=spp,
            seed=seed,
            seed_grad=seed + 0x9E3779B9 % 2**31,
            spp_grad=spp_grad,
        )

    def _make_render_fn(self):
        return self.dr.wrap(source="torch", target="drjit")(self._render_dr)

    def render_drjit(
        self, maps: dict, camera: Camera, *, spp: int = 4, seed: int = 0, spp_grad: int = 0
    ):
        """:meth:`render` for maps that are Dr.Jit tensors (``mi.TensorXf`` (H, W, C)):
        a linear RGBA ``mi.TensorXf``, differentiable w.r.t. them by Dr.Jit's AD, with no
        torch on the way (the loop of ``fit``). ``spp_grad``: samples per pixel of the
        adjoint pass (0 = spp)."""
        for k in MAPS:
            shape = tuple(maps[k].shape)
            if len(shape) != 3 or shape[2] != CHANNELS[k]:
                raise MitextureError(f"{k} map must be (H, W, {CHANNELS[k]}), got {shape}")
        self.set_camera(camera)
        return self._render_dr(*(maps[k] for k in MAPS), int(spp), int(seed) % 2**31, int(spp_grad))

    def render(self, maps: dict, camera: Camera, *, spp: int = 4, seed: int = 0, spp_grad: int = 0):
        """Linear RGBA (H, W, 4) torch tensor, differentiable w.r.t. the maps' torch tensors
        (``spp_grad``: samples per pixel of the adjoint pass, 0 = spp).

        RGB is premultiplied by coverage (the envmap is hidden from the camera), A is the
        pixel coverage of the mesh.
        """
        self.set_camera(camera)
        tensors = [self._as_map(maps[k], k) for k in MAPS]
        return self._render_fn(*tensors, int(spp), int(seed) % 2**31, int(spp_grad))

    def render_image(self, maps: dict, camera: Camera, *, spp: int = 64, seed: int = 0):
        """:meth:`render` without gradients, as a host numpy (H, W, 4) float32 array (the
        one way renders leave the device)."""
        import torch

        from ..tensors import to_numpy

        with torch.no_grad():
            return to_numpy(self.render(maps, camera, spp=spp, seed=seed))

    def _as_map(self, t, name):
        import torch

        t = t if isinstance(t, torch.Tensor) else torch.as_tensor(np.asarray(t, np.float32))
        if t.ndim == 2:
            t = t[..., None]
        if t.ndim != 3 or t.shape[2] != CHANNELS[name]:
            raise MitextureError(
                f"{name} map must be (H, W, {CHANNELS[name]}), got {tuple(t.shape)}"
            )
        # float32 and contiguous: dr.wrap then shares the memory instead of copying
        return t.to(device=self.device, dtype=torch.float32).contiguous()

    def render_aov(self, camera: Camera, *, spp: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
        """Geometry buffers: ``mask`` (H, W) coverage, ``depth`` (H, W, 0 outside),
        ``normal_world`` (H, W, 3) unit, and ``normal`` — the ControlNet-normal map (H, W, 3)
        in [0, 1]: camera-space R = left, G = up, B = towards the viewer, background
        (0.5, 0.5, 1.0)."""
        mi, dr = self.mi, self.dr
        if self._aov_integrator is None:
            self._aov_integrator = mi.load_dict(
                {
                    "type": "aov",
                    "aovs": "dd:depth,nn:sh_normal",
                    # a depth-1 path tracer with hidden emitters adds only the coverage channel A
                    "cov": {"type": "path", "max_depth": 1, "hide_emitters": True},
                }
            )
        self.set_camera(camera)
        with dr.suspend_grad():
            img = mi.render(
                self.scene,
                self.params,
                integrator=self._aov_integrator,
                spp=int(spp),
                seed=int(seed),
            )
        a = np.array(img, dtype=np.float32)
        mask = np.clip(a[..., 3], 0.0, 1.0)
        safe = np.maximum(mask, 1e-6)[..., None]
        depth = np.where(mask > 1e-6, a[..., 4] / safe[..., 0] / self.frame[1], 0.0).astype(
            np.float32
        )
        n = a[..., 5:8]
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
        rot = np.asarray(camera.to_world, np.float64)[:3, :3]  # columns: left, up, forward
        n_cam = n @ rot  # = R^T n per pixel
        enc = np.stack([n_cam[..., 0], n_cam[..., 1], -n_cam[..., 2]], -1) * 0.5 + 0.5
        bg = np.array([0.5, 0.5, 1.0], np.float32)
        normal = enc * mask[..., None] + bg * (1 - mask[..., None])
        return {
            "mask": mask,
            "depth": depth,
            "normal_world": (n * (mask[..., None] > 1e-6)).astype(np.float32),
            "normal": normal.astype(np.float32),
        }


def make_renderer(
    mesh: MeshData,
    envmap: np.ndarray,
    render=None,
    lighting=None,
    *,
    texture_res: int | tuple[int, int],
) -> Renderer:
    """The Renderer that a run's ``render`` (:class:`~mitexture.config.RenderConfig`) and
    ``envmap`` (:class:`~mitexture.config.EnvmapConfig`) sections describe, for maps of
    ``texture_res``; None takes the section's defaults. Every loop, export check, relight and
    evaluation builds its renderer here, so a run is always re-rendered the way it was made."""
    from ..config import EnvmapConfig, RenderConfig

    rc = render if render is not None else RenderConfig()
    lc = lighting if lighting is not None else EnvmapConfig()
    if not isinstance(texture_res, int):
        texture_res = tuple(int(s) for s in texture_res)
    return Renderer(
        mesh,
        np.asarray(envmap, np.float32),
        texture_res=texture_res,
        envmap_scale=lc.scale,
        envmap_rotation_deg=lc.rotation_deg,
        max_depth=rc.max_depth,
        variant=rc.variant,
        threads=rc.threads,
        rfilter=rc.rfilter,
        sampler=rc.sampler,
    )
