"""Command handlers behind ``mitexture.cli`` (imported only once a command runs)."""

from __future__ import annotations

from pathlib import Path

from .errors import MitextureError


def _print_config_help(cls) -> int:
    from .config import field_docs

    for key, default, doc in field_docs(cls):
        print(f"{key} = {default!r}\n    {doc}")
    return 0


def _positive_flag(name: str, value) -> None:
    if value is not None and value <= 0:
        raise MitextureError(f"{name} must be > 0, got {value}")


def _resumed_base(args, command: str, cls) -> dict | None:
    """With --resume, the run's own configuration: flags and --set then change it (and the
    run refuses every change but optim.steps)."""
    if not getattr(args, "resume", False) or not args.out:
        return None
    from .config import to_dict
    from .pipeline.run_folder import RunFolder

    saved = RunFolder(args.out, command).saved_config(cls)
    return to_dict(saved) if saved is not None else None


def fit_config_from_args(args):
    """FitConfig from --config, the dedicated flags and --set overrides (in that order), on
    top of the run's own configuration when resuming."""
    from .config import FitConfig, load_config

    flags = {
        "--steps": ("optim.steps", args.steps),
        "--res": ("render.res", args.res),
        "--spp": ("render.spp", args.spp),
        "--texture-res": ("texture.res", args.texture_res),
        "--max-depth": ("render.max_depth", args.max_depth),
        "--batch": ("optim.batch", args.batch),
    }
    overrides = []
    for name, (key, value) in flags.items():
        _positive_flag(name, value)
        if value is not None:
            overrides.append(f"{key}={value}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.texture:
        overrides.append(f"texture.kind={args.texture}")
    base = _resumed_base(args, "fit", FitConfig)
    return load_config(FitConfig, args.config, overrides + list(args.set), base=base)


def cmd_fit(args) -> int:
    from .config import FitConfig

    if args.help_config:
        return _print_config_help(FitConfig)
    missing = [f"--{n}" for n in ("views", "mesh", "envmap", "out") if not getattr(args, n)]
    if missing:  # checked here, not by argparse, so that --help-config needs no inputs
        raise MitextureError(f"fit needs {', '.join(missing)}")
    cfg = fit_config_from_args(args)
    from .pipeline.fit import run_fit

    metrics = run_fit(
        args.views,
        args.mesh,
        args.envmap,
        args.out,
        cfg,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    t = metrics["timings"]
    print(
        f"wrote {args.out}: train PSNR {metrics['train_psnr_db']:.2f} dB, "
        f"{t['total_s']:.0f} s ({t['ms_per_step']:.0f} ms/step)"
    )
    return 0


def transfer_config_from_args(args, *, personalize_only: bool = False):
    """TransferConfig from --config, the dedicated flags and --set overrides (in that order),
    on top of the run's own configuration when resuming. With the tiny backend the
    personalisation steps (--personalize-steps, personalize --steps) are its prior's."""
    from .config import TransferConfig, load_config, load_transfer_config

    if personalize_only:
        flags = {"--steps": ("personalize.steps", args.steps)}
    else:
        flags = {
            "--steps": ("optim.steps", args.steps),
            "--res": ("render.res", args.res),
            "--texture-res": ("texture.res", args.texture_res),
        }
    overrides = []
    for name, (key, value) in flags.items():
        _positive_flag(name, value)
        if value is not None:
            overrides.append(f"{key}={value}")
    if not personalize_only:
        if args.personalize_steps is not None:
            if args.personalize_steps < 0:
                raise MitextureError("--personalize-steps must be >= 0")
            overrides.append(f"personalize.steps={args.personalize_steps}")
        if args.texture:
            overrides.append(f"texture.kind={args.texture}")
        if args.controlnet:
            overrides.append(f"model.controlnet={args.controlnet}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.backend:
        overrides.append(f"model.backend={args.backend}")
    if args.model:
        overrides.append(f"model.model={args.model}")
        if not args.backend:
            overrides.append("model.backend=diffusers")
    if args.device == "cuda":
        overrides += ["model.device=cuda", "render.variant=cuda_ad_rgb"]
    overrides += list(args.set)
    base = _resumed_base(args, "transfer", TransferConfig)

    def build(extra=()):
        if base is not None:  # fully resolved already: no backend defaults to layer in
            return load_config(TransferConfig, args.config, [*overrides, *extra], base=base)
        return load_transfer_config(args.config, [*overrides, *extra])

    cfg = build()
    steps = args.steps if personalize_only else args.personalize_steps
    if steps is not None and cfg.model.resolved_backend == "tiny":
        # the tiny prior is the personalisation stage: its training steps are the ones asked
        if steps == 0:
            raise MitextureError(
                "the tiny backend trains its prior on the photos: it needs personalisation "
                "steps > 0 (or use --model for a pretrained one)"
            )
        cfg = build([f"tiny.steps={steps}"])
    return cfg


def cmd_transfer(args) -> int:
    from .config import TransferConfig

    if args.help_config:
        return _print_config_help(TransferConfig)
    missing = [f"--{n}" for n in ("images", "mesh", "out") if not getattr(args, n)]
    if missing:
        raise MitextureError(f"transfer needs {', '.join(missing)}")
    cfg = transfer_config_from_args(args)
    from .pipeline.transfer import run_transfer

    metrics = run_transfer(
        args.images,
        args.mesh,
        args.envmap,
        args.out,
        cfg,
        masks_dir=args.masks,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    t = metrics["timings"]
    p = metrics["personalize"]
    how = "cached" if p["cached"] else f"{p['steps_trained']} steps"
    print(
        f"wrote {args.out}: personalised model {p['cache_key']} ({how}), "
        f"{t['steps']} distillation steps, {t['total_s']:.0f} s ({t['ms_per_step']:.0f} ms/step)"
    )
    return 0


def cmd_personalize(args) -> int:
    from .config import TransferConfig

    if args.help_config:
        return _print_config_help(TransferConfig)
    if not args.images:
        raise MitextureError("personalize needs --images")
    cfg = transfer_config_from_args(args, personalize_only=True)
    from .pipeline.transfer import run_personalize

    info = run_personalize(args.images, cfg, masks_dir=args.masks, progress=not args.quiet)
    state = "already cached" if info["cached"] else f"trained {info['steps_trained']} steps"
    print(f"personalised model {info['cache_key']}: {state} -> {info['path']}")
    return 0


def cmd_relight(args) -> int:
    from .pipeline.relight import relight

    _positive_flag("--res", args.res)
    _positive_flag("--spp", args.spp)
    _positive_flag("--views", args.views)
    _positive_flag("--turntable", args.turntable)
    out = relight(
        args.result,
        args.envmap,
        out=args.out,
        n_views=args.views,
        turntable=args.turntable,
        res=args.res,
        spp=args.spp,
        scale=args.scale,
        rotation_deg=args.rotation,
    )
    print(f"wrote {out}")
    return 0


def cmd_export(args) -> int:
    from .pipeline.export import export_result

    _positive_flag("--texture-res", args.texture_res)
    written = export_result(args.result, fmt=args.format, texture_res=args.texture_res)
    for p in written:
        print(p)
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate.command import run_evaluate

    _positive_flag("--res", args.res)
    _positive_flag("--spp", args.spp)
    return run_evaluate(args)


def cmd_sweep(args) -> int:
    from .sweep.command import run_sweep

    _positive_flag("--workers", args.workers)
    return run_sweep(args)


def cmd_demo(args) -> int:
    """Transfer the bundled real photos onto a bundled mesh (the tiny backend's defaults),
    relight the result under a second bundled envmap and write ``OUT/report.html``."""
    from .pipeline.demo import DEMO, run_demo

    _positive_flag("--steps", args.steps)
    print(
        f"demo: scenes/photos/{DEMO.photos} onto the {DEMO.mesh} mesh under "
        f"{DEMO.envmap}, relit under {DEMO.relight_envmap}"
    )
    done = run_demo(Path(args.out), steps=args.steps, progress=not args.quiet)
    msg = f"demo done in {done['seconds']:.0f} s: {done['report']}"
    scores = done["scores"]
    if scores:
        bc = scores["baseline_block_copy"]
        msg += (
            f"\nappearance ratios to the mean-colour texture (< 1 is better): colour "
            f"{scores['colour_ratio']:.2f}, patch {scores['patch_ratio']:.2f} (block copy of "
            f"a photo: {bc['colour_ratio']:.2f}, {bc['patch_ratio']:.2f}); detail ratios to "
            f"the photos': luminance {scores['luminance_detail_ratio']:.2f}, chroma "
            f"{scores['chroma_detail_ratio']:.2f}"
        )
    print(msg)
    return 0
