"""The on-disk cache of personalised denoisers, shared by both backends' eps_psi.

DreamBooth's fine-tuned UNet (:func:`mitexture.guidance.dreambooth.personalize`) and the tiny
prior trained from scratch (:func:`mitexture.guidance.tiny.personalize_tiny`) are cached the
same way: one folder per training, named by a hash of everything that shapes the weights
(each backend computes its own key), holding the weights in the diffusers layout
(``unet/``, safetensors) and ``done.json``. A folder that is there is complete; a lock beside
it makes runs that share photos train once. This module is that protocol; it imports neither
torch nor diffusers.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import PersonalizeConfig
from ..errors import MitextureError
from ..hub import unreadable_message


@dataclass
class PersonalizeResult:
    """The personalised UNet and how it was obtained."""

    unet: object
    key: str
    path: Path | None
    cached: bool
    prompt: str
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def info(self) -> dict:
        """What metrics.json records about the personalisation."""
        return {
            "cache_key": self.key,
            "path": str(self.path) if self.path else None,
            "cached": self.cached,
            "prompt": self.prompt,
            "steps_trained": len(self.losses),
            "loss_first": float(np.mean(self.losses[:10])) if self.losses else None,
            "loss_last": float(np.mean(self.losses[-10:])) if self.losses else None,
            "seconds": self.seconds,
        }


def cache_root(cfg: PersonalizeConfig) -> Path:
    """``personalize.cache_dir``, else ``$MITEXTURE_CACHE`` or ``~/.cache/mitexture``."""
    from ..assets.mesh import default_cache_dir

    return Path(cfg.cache_dir).expanduser() if cfg.cache_dir else default_cache_dir()


def cache_lock(path: Path):
    """Hold an exclusive lock on the cache entry ``path`` (a ``.lock`` file beside it) while
    it is looked up and, on a miss, trained and saved. Runs of a sweep that share photos then
    train the model once: the second waits, then finds it cached."""
    from ..files import lock

    path = Path(path)
    return lock(path.parent / f"{path.name}.lock")


def cached_or_trained(
    path: Path,
    key: str,
    *,
    load: Callable[[], object],
    train: Callable[[], tuple[object, list[float]]],
    info: dict,
    prompt: str = "",
    force: bool = False,
) -> PersonalizeResult:
    """The cache entry ``path`` (key ``key``) loaded by ``load()``, or, when it is absent or
    ``force``, the model ``train()`` returns as (unet, losses), saved there first with
    ``info`` (plus the losses and the key) as its ``done.json``."""
    t0 = time.perf_counter()
    with cache_lock(path):
        if not force and (path / "done.json").is_file():
            return PersonalizeResult(
                load(), key, path, cached=True, prompt=prompt, seconds=time.perf_counter() - t0
            )
        unet, losses = train()
        save_cached(unet, path, {**info, "losses": losses, "key": key})
        # the run goes on with the UNet as cached, not as trained: the two differ in their
        # last bits (measured with diffusers 0.43), and a run that trained must be the run
        # its --resume, which loads, continues (tests/test_transfer.py)
        del unet
        unet = load()
    return PersonalizeResult(
        unet, key, path, cached=False, prompt=prompt, losses=losses,
        seconds=time.perf_counter() - t0,
    )  # fmt: skip


def load_cached(path: Path, load: Callable[[], object]):
    """``load()`` of the cache entry ``path``; a damaged entry (truncated weights, a missing
    file, a bad config) is one line that names it and says how to recover."""
    try:
        return load()
    except Exception as exc:
        raise MitextureError(
            unreadable_message(
                "the cached personalised model", path, exc, "delete that folder to retrain"
            )
        ) from None


def save_cached(unet, path: Path, info: dict) -> None:
    """Write the UNet (safetensors) and ``done.json`` into ``path`` atomically: a folder that
    is there is complete."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    from .models import quiet_libraries

    with quiet_libraries():
        unet.save_pretrained(tmp / "unet", safe_serialization=True)
    (tmp / "done.json").write_text(json.dumps(info))
    if path.exists():  # a concurrent run finished first: theirs is as good as ours
        shutil.rmtree(tmp, ignore_errors=True)
        return
    os.replace(tmp, path)
