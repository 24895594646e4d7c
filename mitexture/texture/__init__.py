"""Texture parameterisations (bitmap pyramid, hash-grid field), texel baking and seam
dilation; :func:`make_texture` builds the one a run's configuration names."""

from __future__ import annotations


def make_texture(
    cfg,
    device: str = "cpu",
    mesh=None,
    *,
    detail_skip: int | None = None,
    backend: str = "torch",
):
    """The texture parameterisation named by ``cfg.texture.kind`` (``cfg``: a FitConfig or
    TransferConfig; the hash-grid field needs ``mesh``, whose surface it is queried on).

    ``detail_skip``: the bitmap pyramid's resolved ``texture.detail_skip`` (``fit`` measures
    it from its views, see :func:`~mitexture.texture.footprint.detail_skip_for`); None uses
    the configured value, with ``auto`` meaning 0.

    ``backend``: ``torch`` (a torch module, for loops with a torch model in them), or
    ``drjit`` for a bitmap pyramid held in Dr.Jit (``fit``'s loop; call after
    ``mitexture.render.init()``). The hash-grid field is always a torch module."""
    from ..errors import MitextureError

    tc = cfg.texture
    if tc.kind == "hashgrid":
        from .hashgrid import HashGridTexture

        if mesh is None:
            raise MitextureError("a hash-grid texture needs the mesh")
        hc = cfg.hashgrid
        return HashGridTexture(
            mesh,
            tc.res,
            levels=hc.levels,
            features=hc.features,
            log2_table=hc.log2_table,
            base_res=hc.base_res,
            per_level_scale=hc.per_level_scale,
            hidden=hc.hidden,
            hidden_layers=hc.hidden_layers,
            init_albedo=tc.init_albedo,
            init_roughness=tc.init_roughness,
            init_metallic=tc.init_metallic,
            roughness_range=(tc.roughness_min, tc.roughness_max),
            seed=cfg.seed,
            device=device,
        )
    # the same pyramid on either side of the bridge
    kw = dict(
        init_albedo=tc.init_albedo,
        init_roughness=tc.init_roughness,
        init_metallic=tc.init_metallic,
        roughness_range=(tc.roughness_min, tc.roughness_max),
        material_skip=tc.material_skip,
        detail_skip=resolve_detail_skip(tc, detail_skip),
    )
    if backend == "drjit" and not tc.chroma_skip:
        from .drjit_bitmap import DrJitBitmapTexture

        return DrJitBitmapTexture(tc.res, tc.levels, **kw)
    from .bitmap import BitmapTexture

    # a grey-detail pyramid (texture.chroma_skip) exists as a torch module only: fit then
    # runs its torch loop, as for the hash-grid field
    return BitmapTexture(tc.res, tc.levels, device=device, chroma_skip=tc.chroma_skip, **kw)


def resolve_detail_skip(tc, measured: int | None = None) -> int:
    """``texture.detail_skip`` as a level count: the configured integer, else ``measured``
    (0 when nothing was measured), capped so the coarsest pyramid level keeps >= 4 texels."""
    skip = tc.detail_skip if tc.detail_skip != "auto" else (measured or 0)
    while skip > 0 and tc.res >> (tc.levels - 1 + skip) < 4:
        skip -= 1
    return int(skip)
