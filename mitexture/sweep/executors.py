"""Where a sweep's runs execute: Ray tasks (a local cluster, or an existing one by address)
or a local process pool. Both take the same run specs, yield records as runs finish, and
turn a worker that died into a failed record instead of a failed sweep."""

from __future__ import annotations

import os
from collections.abc import Iterator

from ..errors import MitextureError, one_line
from .grid import RunSpec
from .run import execute_run


def available_cpus() -> int:
    """CPUs this process may use (the affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def default_workers(runs: list[RunSpec]) -> int:
    """As many runs at once as the CPUs hold at each run's declared CPUs."""
    cpus = max((r.cpus for r in runs), default=1)
    return max(1, available_cpus() // cpus)


def die_with_parent() -> None:
    """In a worker process: have the kernel send it SIGTERM when the sweep that started it
    dies, even by SIGKILL (Linux; elsewhere the sweep's own clean-up is all there is)."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def stop_workers(procs, grace_s: float = 20.0) -> None:
    """SIGTERM every live worker (a run checkpoints the step in flight, then exits), then
    SIGKILL what is still alive after ``grace_s``."""
    import time

    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()


def _crashed(spec: RunSpec, sweep_dir: str, why: str) -> dict:
    """The record of a run whose worker died without reporting (killed, out of memory,
    crashed in native code); written so that results.csv and --resume see it."""
    from ..files import write_json
    from .run import new_record, record_path, run_dir

    rec = new_record(
        spec,
        "failed",
        f"worker died: {why}",
        stage="worker",
        out=str(run_dir(sweep_dir, spec.run_id)),
    )
    write_json(record_path(sweep_dir, spec.run_id), rec)
    return rec


class LocalExecutor:
    """A pool of ``workers`` processes on this machine. Each run gets a fresh process
    (spawned: torch and Dr.Jit thread pools do not survive a fork), so one run's memory or
    a crash in native code never reaches the next."""

    name = "local"

    def __init__(self, workers: int):
        self.workers = workers

    def describe(self) -> str:
        return f"local pool, {self.workers} worker(s)"

    def run(self, runs: list[RunSpec], sweep_dir: str) -> Iterator[dict]:
        import multiprocessing as mp
        import sys
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        kw = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}
        pool = ProcessPoolExecutor(
            self.workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent, **kw
        )
        try:
            futures = {pool.submit(execute_run, r.as_dict(), sweep_dir): r for r in runs}
            for fut in as_completed(futures):
                spec = futures[fut]
                try:
                    yield fut.result()
                except BrokenProcessPool as exc:
                    yield _crashed(spec, sweep_dir, str(exc) or "the process pool broke")
                except Exception as exc:
                    yield _crashed(spec, sweep_dir, f"{type(exc).__name__}: {exc}")
        except BaseException:
            # Ctrl-C / SIGTERM / an error here: the runs stop with the sweep (SIGTERM lets
            # each checkpoint its step first), so no orphan keeps writing its folder
            stop_workers(list(getattr(pool, "_processes", {}).values()))
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """One Ray task per run, declaring the run's CPUs (and GPUs). Without ``address`` a
    local cluster is started for the sweep and stopped after it; with one, the sweep joins
    that cluster and leaves it running. The workers must import the same mitexture (on a
    remote cluster: installed on every node, with the data at the same paths)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None):
        self.address = address
        self.workers = workers
        self._started = False

    def describe(self) -> str:
        if self.address:
            return f"Ray cluster at {self.address}"
        return f"local Ray cluster, {self.workers or available_cpus()} CPU slot(s)"

    def _init(self, runs: list[RunSpec]):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network call, no prompt
        try:
            import ray
        except ImportError:
            raise MitextureError(
                "the Ray executor needs Ray: pip install 'mitexture[ray]' (or use --executor local)"
            ) from None
        if ray.is_initialized():
            return ray
        kw = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
        try:
            if self.address:
                ray.init(address=self.address, **kw)
            else:
                cpus = max(r.cpus for r in runs)
                # the slots bound how many runs go at once; the object store only carries
                # small records, so a small one starts faster and leaves memory to the runs
                ray.init(
                    num_cpus=(self.workers or max(1, available_cpus() // cpus)) * cpus,
                    num_gpus=_gpu_count(),
                    object_store_memory=256 * 1024**2,
                    **kw,
                )
        except Exception as exc:
            where = self.address or "a local cluster"
            raise MitextureError(f"could not start Ray ({where}): {one_line(exc)}") from None
        self._started = True
        return ray

    def run(self, runs: list[RunSpec], sweep_dir: str) -> Iterator[dict]:
        ray = self._init(runs)
        try:
            # max_calls=1: a fresh worker process per run, as the local pool does
            remote = ray.remote(max_calls=1, max_retries=0)(execute_run)
            pending = {}
            for r in runs:
                ref = remote.options(num_cpus=r.cpus, num_gpus=r.gpus, name=r.run_id).remote(
                    r.as_dict(), sweep_dir
                )
                pending[ref] = r
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    spec = pending.pop(ref)
                    try:
                        yield ray.get(ref)
                    except Exception as exc:  # the worker died (RayTaskError, WorkerCrashed)
                        yield _crashed(spec, sweep_dir, one_line(exc))
        except BaseException:
            for ref in pending:  # the runs stop with the sweep, on a remote cluster too
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: S110 - already finished or gone: nothing to stop
                    pass
            raise
        finally:
            if self._started:
                ray.shutdown()
                self._started = False


def _gpu_count() -> int:
    try:
        import torch

        return torch.cuda.device_count()
    except Exception:  # pragma: no cover
        return 0


def make_executor(kind: str, *, address: str | None = None, workers: int | None = None, runs=()):
    """The executor named by ``--executor``."""
    if kind == "ray":
        return RayExecutor(address, workers)
    if kind == "local":
        if address:
            raise MitextureError("--address is for --executor ray")
        return LocalExecutor(workers or default_workers(list(runs)))
    raise MitextureError(f"unknown executor {kind!r} (local or ray)")
