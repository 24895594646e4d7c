"""Texture parameterisations (bitmap pyramid, hash-grid field), texel baking and seam
dilation; :func:`make_texture` builds the one a run's configuration names."""

from __future__ import annotations


def make_texture(cfg, device: str = "cpu", mesh=None):
    """The texture parameterisation named by ``cfg.texture.kind`` (``cfg``: a FitConfig or
    TransferConfig; the hash-grid field needs ``mesh``, whose surface it is queried on)."""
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
    from .bitmap import BitmapTexture

    return BitmapTexture(
        tc.res,
        tc.levels,
        init_albedo=tc.init_albedo,
        init_roughness=tc.init_roughness,
        init_metallic=tc.init_metallic,
        roughness_range=(tc.roughness_min, tc.roughness_max),
        material_skip=tc.material_skip,
        device=device,
    )
