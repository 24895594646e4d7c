"""Command handlers behind ``mitexture.cli`` (imported only once a command runs)."""

from __future__ import annotations

from pathlib import Path

from .errors import MitextureError


def _print_config_help(cfg, other=None, name: str = "") -> int:
    """Every key with the value the run would use (``cfg``) and its docstring; ``other``'s
    value beside it where it differs, marked ``# name:``."""
    from .config import field_docs

    alt = {k: v for k, v, _ in field_docs(other)} if other is not None else {}
    for key, value, doc in field_docs(cfg):
        note = f"  # {name}: {alt[key]!r}" if key in alt and alt[key] != value else ""
        print(f"{key} = {value!r}{note}\n    {doc}")
    return 0


def _check_min(name: str, value, lo: int = 1) -> None:
    if value is not None and value < lo:
        raise MitextureError(f"{name} must be {'> 0' if lo == 1 else f'>= {lo}'}, got {value}")


def _positive_flags(args, *names: str) -> None:
    for name in names:
        _check_min(name, getattr(args, name[2:].replace("-", "_")))


def _require(args, command: str, *names: str) -> None:
    """Checked here, not by argparse, so that --help-config needs no inputs."""
    missing = [f"--{n}" for n in names if not getattr(args, n)]
    if missing:
        raise MitextureError(f"{command} needs {', '.join(missing)}")


def _flag_overrides(args) -> list[str]:
    """The ``key=value`` overrides that the configuration flags given stand for (declared in
    ``cli.RUN_FLAGS``): what they imply first, then their own keys."""
    given = [(f, getattr(args, f.dest)) for f in args.config_flags]
    given = [(f, v) for f, v in given if v is not None and v != ""]
    for f, v in given:
        if f.min is not None and isinstance(v, (int, float)):
            _check_min(f.name, v, f.min)
    implied = [o for f, v in given if f.also for o in f.also(v)]
    return implied + [f"{f.key}={v}" for f, v in given if f.key]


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
    """FitConfig from --config, the configuration flags and --set overrides (in that order),
    on top of the run's own configuration when resuming."""
    from .config import FitConfig, load_config

    base = _resumed_base(args, "fit", FitConfig)
    return load_config(FitConfig, args.config, [*_flag_overrides(args), *args.set], base=base)


def cmd_fit(args) -> int:
    if args.help_config:
        return _print_config_help(fit_config_from_args(args))
    _require(args, "fit", "views", "mesh", "envmap", "out")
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


def transfer_config_from_args(args, extra: tuple[str, ...] = ()):
    """TransferConfig from --config, the configuration flags, --set and ``extra`` overrides
    (in that order), on top of the backend's defaults, or of the run's own configuration when
    resuming. With the tiny backend the personalisation steps (--personalize-steps,
    personalize --steps) are its prior's."""
    from .config import TransferConfig, load_config, load_transfer_config

    overrides = [*_flag_overrides(args), *args.set, *extra]
    base = _resumed_base(args, "transfer", TransferConfig)

    def build(more=()):
        if base is not None:  # fully resolved already: no backend defaults to layer in
            return load_config(TransferConfig, args.config, [*overrides, *more], base=base)
        return load_transfer_config(args.config, [*overrides, *more])

    cfg = build()
    keyed = {f.key: getattr(args, f.dest) for f in args.config_flags}
    steps = keyed.get("personalize.steps")
    if steps is not None and cfg.model.resolved_backend == "tiny":
        # the tiny prior is the personalisation stage: its training steps are the ones asked
        if steps == 0:
            raise MitextureError(
                "the tiny backend trains its prior on the photos: it needs personalisation "
                "steps > 0 (or use --model for a pretrained one)"
            )
        cfg = build([f"tiny.steps={steps}"])
    return cfg


def _print_transfer_help(args) -> int:
    """transfer's (and personalize's) configuration under the backend the command line
    selects, with the other backend's values where they differ."""
    cfg = transfer_config_from_args(args)
    backend = cfg.model.resolved_backend
    other = "diffusers" if backend == "tiny" else "tiny"
    try:
        alt = transfer_config_from_args(args, (f"model.backend={other}",))
    except MitextureError:  # this command line means nothing to the other backend
        alt = None
    default = " (the default without --model)" if backend == "tiny" else ""
    where = f"; '# {other}: X': the value under --backend {other} where it differs" if alt else ""
    print(f"# the values of this command line: the {backend} backend{default}{where}")
    return _print_config_help(cfg, alt, other)


def cmd_transfer(args) -> int:
    if args.help_config:
        return _print_transfer_help(args)
    _require(args, "transfer", "images", "mesh", "out")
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
        f"{t['steps']} distillation steps, {t['total_s']:.0f} s ({t['ms_per_step']:.0f} ms/step), "
        f"exposure x{metrics['exposure']:.3g}"
    )
    return 0


def cmd_personalize(args) -> int:
    if args.help_config:
        return _print_transfer_help(args)
    _require(args, "personalize", "images")
    cfg = transfer_config_from_args(args)
    from .pipeline.transfer import run_personalize

    info = run_personalize(args.images, cfg, masks_dir=args.masks, progress=not args.quiet)
    state = "already cached" if info["cached"] else f"trained {info['steps_trained']} steps"
    print(f"personalised model {info['cache_key']}: {state} -> {info['path']}")
    return 0


def cmd_relight(args) -> int:
    from .pipeline.relight import relight

    _positive_flags(args, "--res", "--spp", "--views", "--turntable")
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

    _positive_flags(args, "--texture-res")
    written = export_result(args.result, fmt=args.format, texture_res=args.texture_res)
    for p in written:
        print(p)
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate.command import run_evaluate

    _positive_flags(args, "--res", "--spp")
    return run_evaluate(args)


def cmd_sweep(args) -> int:
    from .sweep.command import run_sweep

    _positive_flags(args, "--workers")
    return run_sweep(args)


def cmd_demo(args) -> int:
    """Transfer the bundled real photos onto a bundled mesh (the tiny backend's defaults),
    relight the result under a second bundled envmap and write ``OUT/report.html``."""
    from .pipeline.demo import DEMO, run_demo

    _positive_flags(args, "--steps")
    print(
        f"demo: scenes/photos/{DEMO.photos} onto the {DEMO.mesh} mesh under "
        f"{DEMO.envmap}, relit under {DEMO.relight_envmap}"
    )
    done = run_demo(Path(args.out), steps=args.steps, progress=not args.quiet)
    msg = f"demo done in {done['seconds']:.0f} s: {Path(done['report']).resolve()}"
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
