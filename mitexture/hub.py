"""Finding a model in the Hugging Face cache, or snapshotting it from the hub.

A model named by a hub id (``org/name``) is looked up in the user's HF cache first
(``HF_HUB_CACHE``, else ``HF_HOME/hub``, read when asked, not at import) and downloaded only
when it is not there, the hub is allowed (``HF_HUB_OFFLINE`` unset) and reachable. Every
failure is one line that says what to do. A cache entry that is there but unusable (a missing
snapshot, a broken link to a deleted blob, a file that does not load) is reported as damaged,
with the folder to delete, never as "not cached".

huggingface_hub is imported inside the functions: ``import mitexture.hub`` stays cheap.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Sequence
from pathlib import Path
from urllib.parse import urlparse

from .errors import MitextureError, one_line

HUB_PROBE_TIMEOUT_S = 5.0
"""How long the reachability probe waits for a TCP connection to the hub."""

Required = Sequence[str | tuple[str, ...]]
"""Files a usable snapshot holds: each entry a file name, or a tuple of alternatives."""


class DamagedCacheError(MitextureError):
    """The HF cache holds the repo, but not a usable copy of it."""

    def __init__(self, message: str, repo_dir: Path, problem: str):
        super().__init__(message)
        self.repo_dir = repo_dir
        self.problem = problem


def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def hub_offline() -> bool:
    """Whether the environment forbids the hub (``HF_HUB_OFFLINE`` / ``TRANSFORMERS_OFFLINE``)."""
    # read at call time: huggingface_hub.constants froze the environment at import
    from huggingface_hub import constants

    return (
        _env_true("HF_HUB_OFFLINE") or _env_true("TRANSFORMERS_OFFLINE") or constants.HF_HUB_OFFLINE
    )


def hub_cache_dir() -> str:
    """HF_HUB_CACHE, else HF_HOME/hub, as the environment says now (not at import time)."""
    from huggingface_hub import constants

    for name in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(name):
            return os.path.expanduser(os.environ[name])
    if os.environ.get("HF_HOME"):
        return os.path.join(os.path.expanduser(os.environ["HF_HOME"]), "hub")
    return constants.HF_HUB_CACHE


def hub_reachable() -> bool:
    """A TCP connect to the hub endpoint with a short timeout.

    huggingface_hub's HTTP client has no connect timeout of its own (``timeout=None``), so on
    a network that silently drops packets the first API call would hang; this probe bounds
    that. Behind a proxy the direct connect says nothing, so the probe is skipped there.
    """
    from huggingface_hub import constants

    if any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return True
    url = urlparse(os.environ.get("HF_ENDPOINT") or constants.ENDPOINT)
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        with socket.create_connection((url.hostname, port), timeout=HUB_PROBE_TIMEOUT_S):
            return True
    except OSError:
        return False


def looks_like_path(spec: str) -> bool:
    """Whether ``spec`` is meant as a folder (so a missing one is not looked up on the hub)."""
    return spec.startswith(("/", ".", "~")) or "\\" in spec or spec.count("/") > 1


def repo_cache_dir(repo_id: str) -> Path:
    """The HF cache's folder of the model repo ``repo_id`` (``models--org--name``)."""
    return Path(hub_cache_dir()) / ("models--" + repo_id.replace("/", "--"))


def cache_entry_of(path: str | os.PathLike) -> Path | None:
    """The HF cache repo folder (``.../models--org--name``) that ``path`` lies in, or None
    for a path outside any snapshot."""
    p = Path(path)
    for parent in (p, *p.parents):
        if parent.parent.name == "snapshots" and parent.parent.parent.name.startswith(
            ("models--", "datasets--", "spaces--")
        ):
            return parent.parent.parent
    return None


def unreadable_message(
    what: str, folder: str | os.PathLike, exc: BaseException, fix: str = ""
) -> str:
    """One line for a model that is there but does not load: ``what`` (e.g. "the UNet") in
    ``folder`` is corrupt or unreadable, why (the innermost error: for a damaged file that is
    the decoder's complaint, not the loader's wrapper; paths inside ``folder`` shortened),
    and what to do: ``fix``, by default delete the HF cache entry ``folder`` lies in and
    download it again, or replace a folder of the user's own."""
    root, seen = exc, set()
    while id(root) not in seen and (root.__cause__ or root.__context__) is not None:
        seen.add(id(root))
        root = root.__cause__ or root.__context__
    detail = one_line(root, 400).replace(f"{os.fspath(folder)}{os.sep}", "")
    if len(detail) > 120:
        detail = detail[:117] + "..."
    entry = cache_entry_of(folder)
    if entry is None:
        return (
            f"{what} in '{folder}' is corrupt or unreadable ({detail}): "
            f"{fix or 'replace that folder with a good copy'}"
        )
    inside = Path(folder).relative_to(entry)
    return (
        f"{what} in the Hugging Face cache entry {entry} is corrupt or unreadable ({detail}; "
        f"in {inside}): {fix or 'delete that folder and download it again'}"
    )


def _missing(folder: Path, required: Required) -> str | None:
    """Why ``folder`` is not usable (a required file missing or a broken link), or None."""
    for entry in required:
        names = (entry,) if isinstance(entry, str) else tuple(entry)
        if any((folder / n).is_file() for n in names):
            continue
        broken = [n for n in names if (folder / n).is_symlink()]
        if broken:
            return f"{broken[0]} is a broken link to a deleted blob"
        return f"no {' or '.join(names)} in snapshot {folder.name[:12]}"
    return None


def _lookup_problem(repo_dir: Path, exc: Exception) -> str:
    """What a failed cache lookup of an existing repo folder says, in a few words."""
    ref = repo_dir / "refs" / "main"
    try:
        commit = ref.read_text().strip() if ref.is_file() else ""
    except OSError as err:
        return f"refs/main is unreadable ({one_line(err, 120)})"
    if not commit:
        return "it has no refs/main naming a snapshot"
    if not (repo_dir / "snapshots" / commit).is_dir():
        return f"refs/main names commit {commit[:12]}, which has no snapshot folder"
    return one_line(exc, 160)


def cached_snapshot(repo_id: str, patterns: list[str], required: Required) -> Path | None:
    """The HF cache's snapshot of ``repo_id`` holding ``required``; never touches the network.

    None when the cache holds nothing of the repo (or ``repo_id`` is no valid repo id).
    Raises :class:`DamagedCacheError` when it holds the repo but no usable snapshot: an
    interrupted download, a ``refs/main`` naming a missing snapshot, a link to a deleted blob.
    """
    from huggingface_hub import snapshot_download

    repo_dir = repo_cache_dir(repo_id)
    try:
        folder = Path(
            snapshot_download(
                repo_id, allow_patterns=patterns, local_files_only=True, cache_dir=hub_cache_dir()
            )
        )
    except Exception as exc:
        if not ((repo_dir / "refs").is_dir() or (repo_dir / "snapshots").is_dir()):
            return None  # not cached, or not a valid repo id
        problem = _lookup_problem(repo_dir, exc)
    else:
        problem = _missing(folder, required)
        if problem is None:
            return folder
    raise DamagedCacheError(
        f"'{repo_id}' in the Hugging Face cache is damaged or incomplete ({problem}): "
        f"delete {repo_dir} and download it again",
        repo_dir,
        problem,
    )


def snapshot(
    repo_id: str, patterns: list[str], required: Required, words: str, option: str
) -> Path:
    """The cached, else freshly downloaded (``patterns`` only), snapshot folder of ``repo_id``.

    ``words`` name the model in messages ("Stable Diffusion weights"), ``option`` is how the
    user passes a folder instead ("--model DIR"). A damaged cache entry is downloaded again
    when the hub can be reached, else reported as damaged. One-line MitextureError otherwise.
    """
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import RepositoryNotFoundError

    how = (
        f"run `hf download {repo_id}` on a machine with internet and pass {option} "
        "(or copy the cache into HF_HOME)"
    )
    damaged = None
    try:
        folder = cached_snapshot(repo_id, patterns, required)
    except DamagedCacheError as exc:
        damaged, folder = exc, None
    if folder is not None:
        return folder
    if hub_offline() or not hub_reachable():
        if damaged is not None:
            raise MitextureError(
                f"{words} '{repo_id}' in the Hugging Face cache are damaged or incomplete "
                f"({damaged.problem}): delete {damaged.repo_dir} and download them again "
                f"(`hf download {repo_id}`), or pass {option}"
            )
        raise MitextureError(
            f"{words} '{repo_id}' are neither a local folder nor in the Hugging Face cache "
            f"and cannot be downloaded here: {how}"
        )
    try:  # a download also completes a damaged snapshot (missing files, broken links)
        folder = Path(
            snapshot_download(
                repo_id, allow_patterns=patterns, cache_dir=hub_cache_dir(), etag_timeout=10
            )
        )
    except RepositoryNotFoundError as exc:  # GatedRepoError is one too
        raise MitextureError(
            f"{words} '{repo_id}' are not on the Hugging Face hub, or the repo needs a login "
            f"(`hf auth login`): {one_line(exc)}"
        ) from exc
    except Exception as exc:
        raise MitextureError(
            f"{words} '{repo_id}' could not be downloaded ({one_line(exc)}): {how}"
        ) from exc
    problem = _missing(folder, required)
    if problem is not None:
        raise MitextureError(
            f"hub repo '{repo_id}' does not hold {words} ({problem}; downloaded only "
            f"{', '.join(patterns)})"
        )
    return folder
