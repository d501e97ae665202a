"""Where many episodes run: the backends of :func:`eval.rollout.run_episodes`.

* :func:`process_backend`: persistent ``spawn`` worker processes, one episode at a time
  each, talking over their own pipe.  A worker that dies (a segfaulting or exiting
  policy) or overruns the wall-time limit by :data:`KILL_GRACE_S` is killed and
  replaced; its episode is recorded as failed.
* :func:`ray_backend`: :func:`eval.rollout.run_episode` as Ray tasks, on a local
  instance or a cluster; a task past the limit is cancelled.

Both yield the records in completion order.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from typing import Any

from eval.rollout import EpisodeSpec, failed_record, require_ray, run_episode

__all__ = ["process_backend", "ray_backend", "KILL_GRACE_S"]

#: A worker is killed this long after its episode's wall-time limit (the in-episode
#: alarm should have ended it; this catches a policy stuck inside C code).
KILL_GRACE_S = 15.0


def _worker_main(conn) -> None:
    """Worker process: receive ``(index, spec)``, send ``(index, record)``; ``None`` ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the workers
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        index, spec = msg
        conn.send((index, run_episode(spec)))


@contextlib.contextmanager
def _single_threaded_children():
    """Worker processes use one BLAS/OpenMP thread each (``workers`` are the parallelism)."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {n: os.environ.get(n) for n in names}
    for n in names:
        os.environ.setdefault(n, "1")
    try:
        yield
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


class _Worker:
    def __init__(self, ctx):
        self.conn, child = ctx.Pipe(duplex=True)
        with _single_threaded_children():
            self.process = ctx.Process(target=_worker_main, args=(child,), daemon=True)
            self.process.start()
        child.close()
        self.task: tuple[int, EpisodeSpec, float] | None = None

    def send(self, index: int, spec: EpisodeSpec) -> None:
        self.task = (index, spec, time.monotonic())
        self.conn.send((index, spec))

    def kill(self) -> int | None:
        self.process.kill()
        self.process.join(5)
        with contextlib.suppress(OSError):
            self.conn.close()
        return self.process.exitcode

    def stop(self) -> None:
        with contextlib.suppress(OSError, BrokenPipeError):
            self.conn.send(None)
        self.process.join(5)
        if self.process.is_alive():
            self.kill()


def process_backend(specs: list[EpisodeSpec], workers: int) -> Iterator[dict]:
    """Run ``specs`` in ``workers`` persistent spawn processes; yield records as they finish."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = list(enumerate(specs))[::-1]
    pool = [_Worker(ctx) for _ in range(min(workers, len(specs)))]
    try:
        while pending or any(w.task for w in pool):
            for w in pool:
                if w.task is None and pending:
                    w.send(*pending.pop())
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy], timeout=0.5)
            for k, w in enumerate(pool):
                if w.task is None:
                    continue
                _, spec, started = w.task
                lost = None
                if w.conn in ready:
                    try:
                        _, record = w.conn.recv()
                    except (EOFError, OSError):  # the process is gone (segfault, os._exit, killed)
                        code = w.kill()
                        lost = f"the worker process died (exit code {code}) while running the episode"
                    else:
                        w.task = None
                        yield record
                        continue
                elif time.monotonic() - started > spec.timeout_s + KILL_GRACE_S:
                    w.kill()
                    lost = f"exceeded the per-episode wall-time limit of {spec.timeout_s:g} s; the worker was killed"
                if lost is not None:
                    pool[k] = _Worker(ctx)
                    yield failed_record(spec, lost, time.monotonic() - started)
    finally:
        for w in pool:
            if w.task is None:
                w.stop()
            else:
                w.kill()


def ray_backend(specs: list[EpisodeSpec], workers: int, address: str | None) -> Iterator[dict]:
    """Run ``specs`` as Ray tasks, at most ``workers`` in flight; yield records as they finish."""
    ray = require_ray()
    started_here = not ray.is_initialized()
    if started_here:
        options = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=max(1, workers), **options)
    task = ray.remote(num_cpus=1, max_retries=0)(run_episode)
    pending = list(specs)[::-1]
    in_flight: dict[Any, tuple[EpisodeSpec, float]] = {}
    try:
        while pending or in_flight:
            while pending and len(in_flight) < max(1, workers):
                spec = pending.pop()
                in_flight[task.remote(spec)] = (spec, time.monotonic())
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
            for ref in ready:
                spec, started = in_flight.pop(ref)
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayError as exc:
                    yield failed_record(
                        spec, f"Ray task failed: {type(exc).__name__}: {exc}", time.monotonic() - started
                    )
            now = time.monotonic()
            for ref, (spec, started) in list(in_flight.items()):
                if now - started > spec.timeout_s + KILL_GRACE_S:
                    ray.cancel(ref, force=True)
                    del in_flight[ref]
                    yield failed_record(
                        spec,
                        f"exceeded the per-episode wall-time limit of {spec.timeout_s:g} s; the Ray task was cancelled",
                        now - started,
                    )
    finally:
        for ref in in_flight:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()
