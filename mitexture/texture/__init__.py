"""Texture parameterisations (bitmap pyramid, hash-grid field), texel baking and seam
dilation; :func:`make_texture` builds the one a run's configuration names.

Every parameterisation implements :class:`~mitexture.texture.protocol.Texture` (what the
Trainer, ``fit``, ``transfer`` and the result reader ask of it) and is registered under its
``texture.kind`` with :func:`register_texture`: a new one is a module and one registration.
"""

from __future__ import annotations

from collections.abc import Callable

TextureFactory = Callable[..., object]
"""``factory(cfg, *, device, mesh, detail_skip, backend, checkpoint)`` -> a
:class:`~mitexture.texture.protocol.Texture` (the arguments as :func:`make_texture`'s)."""

_FACTORIES: dict[str, TextureFactory] = {}


def register_texture(kind: str, factory: TextureFactory) -> None:
    """Make ``texture.kind`` ``kind`` build its texture with ``factory`` (a later
    registration of the same kind replaces the earlier one)."""
    _FACTORIES[kind] = factory


def texture_kinds() -> tuple[str, ...]:
    """The registered ``texture.kind`` names."""
    return tuple(_FACTORIES)


def make_texture(
    cfg,
    device: str = "cpu",
    mesh=None,
    *,
    detail_skip: int | None = None,
    backend: str = "torch",
    checkpoint: dict | None = None,
):
    """The texture parameterisation registered for ``cfg.texture.kind`` (``cfg``: a
    FitConfig or TransferConfig; the hash-grid field needs ``mesh``, whose surface it is
    queried on).

    ``detail_skip``: the bitmap pyramid's resolved ``texture.detail_skip`` (``fit`` measures
    it from its views, see :func:`~mitexture.texture.footprint.detail_skip_for`); None uses
    the configured value, with ``auto`` meaning 0.

    ``backend``: the side of the bridge the caller's loop would have the maps on: ``torch``
    (a torch module, for loops with a torch model in them), or ``drjit`` (``fit``'s loop;
    call after ``mitexture.render.init()``) where the kind has a Dr.Jit form; the texture's
    own ``backend`` says which it got (``fit``'s step takes either: a torch texture's maps
    cross the bridge into it).

    ``checkpoint``: a texture ``state_dict`` the texture is built to load (what the
    configuration leaves to measurement, the pyramid's detail_skip, is read off it)."""
    from ..errors import MitextureError

    kind = cfg.texture.kind
    factory = _FACTORIES.get(kind)
    if factory is None:
        known = ", ".join(sorted(_FACTORIES))
        raise MitextureError(f"texture.kind {kind!r} is not a registered texture ({known})")
    return factory(
        cfg,
        device=device,
        mesh=mesh,
        detail_skip=detail_skip,
        backend=backend,
        checkpoint=checkpoint,
    )


def _bitmap(cfg, *, device, mesh, detail_skip, backend, checkpoint):
    """The bitmap pyramid, in Dr.Jit for a ``drjit`` loop, else a torch module."""
    from ..errors import MitextureError

    tc = cfg.texture
    if checkpoint is not None:
        detail_skip = checkpoint_detail_skip(checkpoint, tc.res)
    # the same pyramid on either side of the bridge
    kw = dict(
        init_albedo=tc.init_albedo,
        init_roughness=tc.init_roughness,
        init_metallic=tc.init_metallic,
        roughness_range=(tc.roughness_min, tc.roughness_max),
        material_skip=tc.material_skip,
        metallic_margin=tc.metallic_margin,
        detail_skip=resolve_detail_skip(tc, detail_skip),
    )
    if tc.albedo_space != "linear":
        if backend != "drjit" or tc.chroma_skip:
            raise MitextureError(
                f"texture.albedo_space {tc.albedo_space!r} needs fit's Dr.Jit bitmap "
                "(not transfer, not texture.chroma_skip)"
            )
        kw["albedo_space"] = tc.albedo_space
    if backend == "drjit" and not tc.chroma_skip:
        from .drjit_bitmap import DrJitBitmapTexture

        return DrJitBitmapTexture(tc.res, tc.levels, **kw)
    from .bitmap import BitmapTexture

    # a grey-detail pyramid (texture.chroma_skip) exists as a torch module only: fit's step
    # then brings its maps across the bridge, as the hash-grid field's
    return BitmapTexture(
        tc.res,
        tc.levels,
        device=device,
        chroma_skip=tc.chroma_skip,
        grey_detail=tc.grey_detail,
        **kw,
    )


def _hashgrid(cfg, *, device, mesh, detail_skip, backend, checkpoint):
    """The hash-grid field over ``mesh`` (always a torch module)."""
    from ..errors import MitextureError
    from .hashgrid import HashGridTexture

    if mesh is None:
        raise MitextureError("a hash-grid texture needs the mesh")
    tc, hc = cfg.texture, cfg.hashgrid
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


register_texture("bitmap", _bitmap)
register_texture("hashgrid", _hashgrid)


def resolve_detail_skip(tc, measured: int | None = None) -> int:
    """``texture.detail_skip`` as a level count: the configured integer, else ``measured``
    (0 when nothing was measured), capped so the coarsest pyramid level keeps >= 4 texels."""
    skip = tc.detail_skip if tc.detail_skip != "auto" else (measured or 0)
    while skip > 0 and tc.res >> (tc.levels - 1 + skip) < 4:
        skip -= 1
    return int(skip)


def checkpoint_detail_skip(state: dict, res: int) -> int | None:
    """The levels a bitmap pyramid's ``state_dict`` leaves out, read off its finest level's
    size (``res`` / 2**skip); None when it holds no pyramid."""
    import math

    finest = state.get("pyramid.0")
    if finest is None:
        return None
    return max(0, round(math.log2(res / max(1, finest.shape[-1]))))
