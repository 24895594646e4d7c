"""The ``mitexture`` command line. Heavy imports live inside the command handlers so that
``mitexture --help`` stays fast."""

from __future__ import annotations

import argparse
import os
import sys
import typing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable


@dataclass(frozen=True)
class Flag:
    """A flag that stands for a configuration key, declared once: the parser takes its type
    and choices from the key's field; the command turns it into ``key=value`` (before
    ``--set``, which wins)."""

    name: str
    key: str | None
    help: str
    min: int | None = 1
    """Smallest number accepted (a one-line error below it), or None."""
    choices: tuple[str, ...] | Callable[[], tuple[str, ...]] | None = None
    """The choices offered, or a function giving them when the parser is built (default:
    the field's Literal choices)."""
    also: Callable[[Any], tuple[str, ...]] | None = None
    """Further ``key=value`` the flag's value stands for, applied before every flag's own."""

    @property
    def dest(self) -> str:
        return self.name[2:].replace("-", "_")


RUN_FLAGS = {
    "fit": (
        Flag("--steps", "optim.steps", "optimisation steps"),
        Flag("--res", "render.res", "render resolution (views are resampled to it)"),
        Flag(
            "--spp",
            "render.spp",
            "samples per pixel of each step's image (of the last stage's with "
            "render.spp_start; its gradient pass: render.spp_grad)",
        ),
        Flag("--texture-res", "texture.res", "texture resolution"),
        Flag(
            "--texture",
            "texture.kind",
            "texture parameterisation: bitmap pyramid (default) or hash-grid neural field",
            choices=lambda: _texture_kinds(),
        ),
        Flag("--max-depth", "render.max_depth", "path depth (2 = direct light)"),
        Flag("--batch", "optim.batch", "views rendered per step"),
        Flag(
            "--device",
            None,
            "cuda: render with Mitsuba's cuda_ad_rgb variant (an NVIDIA GPU)",
            choices=("cpu", "cuda"),
            also=lambda v: ("render.variant=cuda_ad_rgb",) if v == "cuda" else (),
        ),
    ),
    "model": (
        Flag(
            "--backend",
            "model.backend",
            "tiny: a prior trained on the photos, no pretrained weights (default without "
            "--model); diffusers: Stable Diffusion + ControlNet",
            choices=("tiny", "diffusers"),
        ),
        Flag(
            "--model",
            "model.model",
            "diffusers model: hub id or folder (default: stable-diffusion-v1-5/"
            "stable-diffusion-v1-5 with --backend diffusers)",
            also=lambda v: ("model.backend=diffusers",),
        ),
        Flag(
            "--device",
            None,
            "cuda: denoisers on the GPU and Mitsuba's cuda_ad_rgb variant",
            choices=("cpu", "cuda"),
            also=lambda v: (
                ("model.device=cuda", "render.variant=cuda_ad_rgb") if v == "cuda" else ()
            ),
        ),
    ),
    "transfer": (
        Flag(
            "--controlnet",
            "model.controlnet",
            "ControlNet hub id or folder, or none (default: normal ControlNet)",
        ),
        Flag("--steps", "optim.steps", "distillation steps"),
        Flag(
            "--personalize-steps",
            "personalize.steps",
            "DreamBooth steps; 0 = none, eps_psi is the base model (--model only: the tiny "
            "backend's prior is trained for tiny.steps and cannot skip)",
            min=0,
        ),
        Flag("--res", "render.res", "render resolution during distillation"),
        Flag("--texture-res", "texture.res", "texture resolution"),
        Flag(
            "--texture",
            "texture.kind",
            "texture parameterisation",
            choices=lambda: _texture_kinds(),
        ),
    ),
    "personalize": (Flag("--steps", "personalize.steps", "DreamBooth steps"),),
}
"""The flags of fit, transfer and personalize that set configuration keys (model: the
denoiser flags of transfer and personalize)."""


def _texture_kinds() -> tuple[str, ...]:
    """The registered texture parameterisations (the registry imports no torch)."""
    from .texture import texture_kinds

    return texture_kinds()


def _add_flags(p: argparse.ArgumentParser, command: str, flags) -> None:
    from .config import FitConfig, TransferConfig, key_type

    cls = FitConfig if command == "fit" else TransferConfig
    for f in flags:
        tp = key_type(cls, f.key) if f.key else str
        literal = typing.get_origin(tp) is typing.Literal
        choices = f.choices() if callable(f.choices) else f.choices
        choices = choices or (typing.get_args(tp) if literal else None)
        kind = tp if tp in (int, float) else None
        p.add_argument(f.name, type=kind, choices=choices, help=f.help)
    p.set_defaults(config_flags=(*(p.get_default("config_flags") or ()), *flags))


def _common_args(p: argparse.ArgumentParser, command: str, *, run: bool = True) -> None:
    p.add_argument("--config", help="YAML preset (see configs/)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set optim.lr=0.01 (repeatable)",
    )
    if run:
        p.add_argument(
            "--resume", action="store_true", help="continue a killed run from its checkpoint"
        )
        p.add_argument(
            "--overwrite",
            action="store_true",
            help="replace the result in --out (only the files a result owns; never a folder "
            "that holds the run's inputs or is not a result)",
        )
    _add_flags(p, command, (Flag("--seed", "seed", "random seed", min=None),))
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--help-config",
        action="store_true",
        help="list every config key (with the value a run would use) and exit",
    )


def _model_args(p: argparse.ArgumentParser, command: str) -> None:
    p.add_argument("--masks", help="folder of foreground masks named like the photos")
    _add_flags(p, command, RUN_FLAGS["model"])


def _version() -> str:
    """The installed distribution's version (the package's own when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mitexture")
    except PackageNotFoundError:
        from . import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mitexture",
        description="Image-guided, relightable PBR textures (albedo, roughness, metallic) "
        "for meshes, on Mitsuba 3.",
    )
    parser.add_argument("--version", action="version", version=f"mitexture {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("fit", help="fit texture maps to calibrated photos under a known envmap")
    p.add_argument("--views", help="folder with transforms.json and images (required)")
    p.add_argument("--mesh", help="mesh file: OBJ, PLY, glTF/GLB (required)")
    p.add_argument("--envmap", help="HDR environment map, .hdr or .exr (required)")
    p.add_argument("--out", help="result folder (required)")
    _add_flags(p, "fit", RUN_FLAGS["fit"])
    _common_args(p, "fit")

    p = sub.add_parser(
        "transfer",
        help="texture a mesh after 3-5 photos of an object (DreamBooth + PGSD)",
        description="TextureDreamer: personalise a diffusion model on the photos, then distil "
        "it into relightable texture maps of the mesh with geometry-aware score distillation.",
    )
    p.add_argument("--images", help="folder of photos; alpha or --masks gives the foreground")
    p.add_argument("--mesh", help="target mesh: OBJ, PLY, glTF/GLB (required)")
    p.add_argument("--out", help="result folder (required)")
    p.add_argument("--envmap", help="HDR envmap lighting the renders (default: soft studio)")
    _model_args(p, "transfer")
    _add_flags(p, "transfer", RUN_FLAGS["transfer"])
    _common_args(p, "transfer")

    p = sub.add_parser(
        "personalize",
        help="DreamBooth stage alone: fine-tune the model on the photos (cached)",
    )
    p.add_argument("--images", help="folder of photos (required)")
    _model_args(p, "personalize")
    _add_flags(p, "personalize", RUN_FLAGS["personalize"])
    _common_args(p, "personalize", run=False)

    p = sub.add_parser("relight", help="render a result under new envmaps")
    p.add_argument("result", help="result folder")
    p.add_argument("--envmap", action="append", required=True, help="envmap (repeatable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--views", type=int, default=None, help="number of views (default: the 4 standard ones)"
    )
    g.add_argument(
        "--turntable", type=int, default=None, metavar="N", help="also write an N-frame turntable"
    )
    p.add_argument("--out", help="output folder (default RESULT/relight)")
    p.add_argument("--res", type=int, default=512, help="image size")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel")
    p.add_argument("--scale", type=float, default=1.0, help="envmap scale")
    p.add_argument("--rotation", type=float, default=0.0, help="envmap rotation about +Y (degrees)")

    p = sub.add_parser("export", help="regenerate a result's exports from its checkpoint")
    p.add_argument("result", help="result folder")
    p.add_argument("--format", choices=["glb", "obj", "mitsuba", "all"], default="all")
    p.add_argument(
        "--texture-res",
        type=int,
        help="re-sample (bitmap) or re-bake (hash-grid field) the maps at this resolution",
    )

    p = sub.add_parser(
        "evaluate",
        help="score a result against its photos: appearance SWD, CLIP similarity, relighting",
    )
    p.add_argument("result", help="result folder (from transfer, fit or a sweep)")
    p.add_argument("--images", required=True, help="folder of the photos to compare with")
    p.add_argument("--masks", help="folder of foreground masks named like the photos")
    p.add_argument(
        "--envmap",
        action="append",
        default=[],
        help="also render and score under this envmap (repeatable): relighting evaluation",
    )
    p.add_argument(
        "--relight-envmap",
        default="auto",
        metavar="PATH",
        help="the second light every result is scored under, its scores 'relit' (default: "
        "the bundled soft sky scenes/envmaps/mud_road_puresky.hdr, the studio "
        "studio_small_03.hdr for a run lit by that sky); none to skip",
    )
    p.add_argument(
        "--clip",
        default=None,
        help="CLIP model, hub id or folder (default: openai/clip-vit-base-patch32 when its "
        "weights are on disk); none to skip",
    )
    p.add_argument("--out", help="JSON file for the scores (default RESULT/evaluation.json)")
    p.add_argument("--res", type=int, default=256, help="render size of the standard views")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel of the standard views")

    p = sub.add_parser(
        "sweep",
        help="run a grid of transfers (photo sets x meshes x envmaps x presets x seeds)",
        description="Run every combination of a GRID.yaml as its own transfer, evaluate it, "
        "and collect results.csv, results.md and a contact sheet. Runs are Ray tasks (a local "
        "cluster unless --address is given) or processes of a local pool.",
    )
    p.add_argument("grid", help="GRID.yaml (see configs/sweeps/)")
    p.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="ray",
        help="ray (default): one Ray task per run; local: a process pool",
    )
    p.add_argument("--address", help="address of an existing Ray cluster (e.g. ray://host:10001)")
    p.add_argument("--workers", type=int, help="runs at once (default: cpus / cpus per run)")
    p.add_argument("--out", help="sweep folder (default: the grid's out:, else sweep_out)")
    p.add_argument("--resume", action="store_true", help="skip finished runs, continue killed ones")
    p.add_argument("--dry-run", action="store_true", help="list the runs and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = sub.add_parser(
        "demo",
        help="transfer the bundled photos (scenes/) onto a bundled mesh, relight, write a report",
    )
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--steps", type=int, help="distillation steps")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="accepted for symmetry: an earlier demo output in --out is always replaced, any "
        "other folder never",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _sigterm_as_interrupt() -> None:
    """SIGTERM (``kill``, a scheduler, a sweep stopping its workers) unwinds like Ctrl-C: a
    run checkpoints and cleans up, a sweep stops its workers. Main thread only."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():

        def interrupt(signum, frame):
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, interrupt)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from .errors import MitextureError, one_line

    _sigterm_as_interrupt()
    try:
        from . import commands

        return getattr(commands, f"cmd_{args.command}")(args) or 0
    except MitextureError as exc:
        print(f"mitexture: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, read-only folder, permissions: the file and why
        where = f" {exc.filename}" if exc.filename else ""
        print(f"mitexture: error:{where}: {exc.strerror or one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "mitexture: interrupted (a run with checkpoints continues with --resume)",
            file=sys.stderr,
        )
        return 130
    except Exception as exc:  # an unexpected failure: one line unless debugging
        if os.environ.get("MITEXTURE_DEBUG"):
            raise
        print(
            f"mitexture: internal error: {one_line(exc)} (set MITEXTURE_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
