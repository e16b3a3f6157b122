"""Process pools whose workers set themselves up once (a policy, an expert, a NavEnv): the rollout
workers of collection, of DAgger, of closed-loop validation and of the evaluation.

An exception in a multiprocessing Pool initializer kills the worker, and the pool starts another,
which fails again, forever (hundreds of tracebacks a minute). Here the initializer keeps the error;
the worker's first job raises it as WorkerStartError, which stops the pool, and `worker_pool` turns
it into the project's one-line error in the parent (exit 2).

The workers are forked from a fork server (multiprocessing's "forkserver"): a clean process started once
per stage that has imported what the workers run (torch, PyBullet, the environment, the policies), so a
stage's later pools (the DAgger rounds, the validation, the test split) start in milliseconds instead of
each worker importing torch anew (about 1.4 s a pool here). The server is started by the stage's first
pool and has run nothing, so a forked worker starts as a spawned one would; from another directory than
the repository root the preload is skipped and the workers import as they start (slower, the same results).
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp

import torch

from common.cli import user_error

STATE: dict = {}  # this worker's objects, as its setup function returned them
PRELOAD = ["common.rollouts", "common.dagger"]  # what the fork server imports (an ImportError is skipped)


class WorkerStartError(RuntimeError):
    pass


def _start(setup, args) -> None:
    torch.set_num_threads(1)  # the workers share the machine's cores between them
    try:
        STATE.update(setup(*args))
    except Exception as exc:  # raised here, the pool would respawn failing workers forever
        STATE["start_error"] = f"{type(exc).__name__}: {exc}"


def worker_state() -> dict:
    """This worker's objects; raises WorkerStartError if its setup failed (call it first in every job)."""
    if "start_error" in STATE:
        raise WorkerStartError(f"a rollout worker could not start: {STATE['start_error']}")
    return STATE


CAPPED = set()  # (asked, jobs) already said


@contextlib.contextmanager
def worker_pool(workers: int, setup, *args, jobs: int | None = None):
    """A Pool of `workers` processes forked from the fork server, each set up by `setup(*args)` (a
    module-level function returning a dict of objects, read in jobs through worker_state()); no more
    processes than `jobs`, where the caller knows how many (said once: the results do not depend on it)."""
    if jobs is not None and workers > max(jobs, 1):
        if (workers, jobs) not in CAPPED:
            print(f"[workers] {workers} workers for {jobs} jobs: using {max(jobs, 1)}", flush=True)
            CAPPED.add((workers, jobs))
        workers = max(jobs, 1)
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    with context.Pool(workers, _start, (setup, args)) as pool:
        try:
            yield pool
        except WorkerStartError as exc:
            pool.terminate()
            user_error(str(exc))
