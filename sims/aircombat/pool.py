"""A pool of host-simulator envs stepped as one batch, so the JAX policy runs once per step on all of them.

In-process (`num_workers=0`, the fastest on 2 cores: aircombat.md Sec. 16) or in worker processes that
share actions and outputs through one shared-memory block; both auto-reset in the same step, as
`envs_jax/core.py` does (`info["final_obs"]` kept). Env i is first reset with `seed + i`.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import pickle
import sys
import time
import types
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import connection
from multiprocessing.shared_memory import SharedMemory
from typing import TYPE_CHECKING, Any

import numpy as np

from sims.aircombat.pool_worker import EnvRunner, Layout, WorkerError, layout_nbytes, layout_views, worker_main

if TYPE_CHECKING:
    import gymnasium

# spawn, not fork: a parent that has imported JAX runs XLA threads, and a forked child inherits their locks
# in whatever state they were (JAX warns; the child can deadlock). A spawned worker is a fresh interpreter
# that imports numpy, pool_worker and env_fn's module only (_hidden_main); forkserver, as safe, leaves a
# server process behind.
_START_METHOD = "spawn"


class PoolTimeoutError(TimeoutError):
    """A worker did not answer within the pool's timeout. The pool is unusable afterwards: close() it."""


@contextlib.contextmanager
def _hidden_main():
    """Show multiprocessing a bare __main__ while a worker starts, so that spawn does not re-run the main script.

    An entry point importing JAX at the top would load it into every worker (1.2 s and 120 MB each, measured
    here). The price: env_fn cannot live in the main script (pickling it then fails in the parent, clearly).
    """
    main = sys.modules["__main__"]
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


@dataclass
class _Worker:
    process: Any  # multiprocessing Process
    conn: Any  # parent end of its Pipe
    first: int  # its envs are first .. first + count - 1
    count: int
    restarts: int = 0


def _shutdown(workers: list[_Worker], runner: EnvRunner | None, shm: SharedMemory | None, polite: list[bool]) -> None:
    """Stop the workers (close command, then SIGTERM, then SIGKILL), close in-process envs, unlink the memory."""
    for worker in workers if polite[0] else []:
        with contextlib.suppress(OSError):  # already dead
            worker.conn.send(("close", None))
    deadline = time.monotonic() + (5.0 if polite[0] else 0.0)
    for worker in workers:
        worker.process.join(max(0.0, deadline - time.monotonic()))
        for stop in (worker.process.terminate, worker.process.kill):
            if worker.process.is_alive():
                stop()
                worker.process.join(2.0)
        worker.conn.close()
    workers.clear()
    if runner is not None:
        runner.close()
    if shm is not None:
        # BufferError: a caller still holds a view; the mapping goes with it, and unlink still frees the name
        with contextlib.suppress(BufferError):
            shm.close()
        shm.unlink()


class EnvPool:
    """`num_envs` gymnasium envs stepped as one batch: in-process (num_workers=0) or in `num_workers` processes.

    Shapes (N = num_envs, D = flat observation size, A = number of discrete actions, C = continuous size):
      reset() -> obs (N, D) float32, info {"action_mask": (N, A) bool, "restarted": list[int]}
      step(a_d (N,) int, a_c (N, C) float32) -> obs (N, D) float32, reward (N,) float32,
        terminated (N,) bool, truncated (N,) bool, info {"action_mask": (N, A) bool, "final_obs": (N, D)
        float32, "episodes": list[(env_index, episode dict)], "restarted": list[int]}
    Returned arrays are copies, safe to keep.

    A worker that dies (crash, signal, os._exit) is restarted with fresh envs, which are reset with seed
    `seed + i + num_envs * r` on its r-th restart; their env indices are listed in info["restarted"] and
    their step output is the fresh reset observation with reward 0, terminated False, truncated True and
    final_obs the last observation the pool returned for them: the learner cuts the episode there and
    bootstraps from that observation. Each wait on a worker is bounded by `timeout_s` (building and
    restarting workers by `start_timeout_s`); in-process calls cannot be interrupted and have no timeout.
    """

    def __init__(
        self,
        env_fn: Callable[[], gymnasium.Env],
        num_envs: int,
        num_workers: int = 0,
        seed: int = 0,
        timeout_s: float = 60.0,
        start_timeout_s: float = 120.0,
    ):
        if num_envs < 1:
            raise ValueError(f"an EnvPool needs num_envs >= 1, got {num_envs}")
        if not 0 <= num_workers <= num_envs:
            raise ValueError(f"need 0 <= num_workers <= num_envs, got {num_workers} workers for {num_envs} envs")
        probe = env_fn()  # the spaces size the shared arrays before any worker exists
        self.single_observation_space = probe.observation_space
        self.single_action_space = probe.action_space
        probe.close()
        self.env_fn, self.num_envs, self.num_workers, self.seed = env_fn, num_envs, num_workers, seed
        self.timeout_s, self.start_timeout_s = timeout_s, start_timeout_s
        self.obs_dim = int(np.prod(self.single_observation_space.shape))
        num_discrete = int(self.single_action_space[0].n)
        self.action_dim = int(self.single_action_space[1].shape[0])
        n, d = num_envs, self.obs_dim
        # the shared arrays, env axis first: the envs write the first six, the parent the actions a_d, a_c
        names = ("obs", "final_obs", "reward", "terminated", "truncated", "action_mask", "a_d", "a_c")
        shapes = ((n, d), (n, d), (n,), (n,), (n,), (n, num_discrete), (n,), (n, self.action_dim))
        dtypes = ("float32", "float32", "float32", "bool", "bool", "bool", "int64", "float32")
        self._layout: Layout = dict(zip(names, zip(shapes, dtypes, strict=True), strict=True))
        nbytes = layout_nbytes(self._layout)
        self._workers: list[_Worker] = []
        self._runner: EnvRunner | None = None
        self._shm: SharedMemory | None = None
        self._polite = [True]  # cleared when a worker may be stuck, so close() does not wait on it
        self._broken: str | None = None
        self._has_reset = False
        self._recording = False
        self._last_obs = np.zeros((n, d), np.float32)
        if num_workers == 0:
            self._arrays = layout_views(bytearray(nbytes), self._layout)
            self._runner = EnvRunner(env_fn, 0, num_envs)
        else:
            self._arrays = self._open_transport(nbytes)
        # registered before any worker starts, so a failed start (or a pool never closed) still cleans up
        self._finalizer = weakref.finalize(self, _shutdown, self._workers, self._runner, self._shm, self._polite)
        blocks = np.array_split(np.arange(num_envs), max(num_workers, 1))
        try:
            for block in blocks if num_workers else []:
                self._workers.append(self._start(int(block[0]), len(block)))
            dead = self._wait(list(range(num_workers)), self.start_timeout_s, "start")[1]
            if dead:
                raise RuntimeError(f"{self._describe(dead[0])} died while building its envs; see its stderr")
        except BaseException:
            self.close()
            raise

    def _open_transport(self, nbytes: int) -> dict[str, np.ndarray]:
        """The arrays the workers and the parent share: one shared-memory block (sims.aircombat.ray_pool's actors
        send their rows instead)."""
        self._ctx = mp.get_context(_START_METHOD)
        self._shm = SharedMemory(create=True, size=nbytes)
        return layout_views(self._shm.buf, self._layout)

    @property
    def worker_pids(self) -> list[int]:
        """Process ids of the live workers, in worker order ([] in-process)."""
        return [worker.process.pid for worker in self._workers]

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env: env i with `seed + i`; seed=None: the pool's seed at the first call, later each env's RNG.

        Returns obs (N, D) float32 and info {"action_mask": (N, A) bool, "restarted": list[int]}.
        """
        self._check_usable()
        seed = self.seed if seed is None and not self._has_reset else seed
        seeds = None if seed is None else [seed + i for i in range(self.num_envs)]
        self._has_reset = True
        with self._guard("reset"):
            if self._runner is not None:
                self._runner.reset(self._arrays, seeds)
                restarted, recorded = [], self._runner.take_recorded()
            else:
                blocks = [None if seeds is None else seeds[w.first : w.first + w.count] for w in self._workers]
                replies, restarted = self._command("reset", blocks)
                recorded = [item for reply in replies if reply for item in reply[1]]
        obs = self._arrays["obs"].copy()
        self._last_obs = obs.copy()
        info = {"action_mask": self._arrays["action_mask"].copy(), "restarted": restarted}
        return obs, info | ({"recorded": recorded} if self._recording else {})

    def step(self, a_d: np.ndarray, a_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Step every env once with a_d (N,) int and a_c (N, C) float32, auto-resetting the ended ones.

        Returns (obs, reward, terminated, truncated, info) with the shapes of the class docstring.
        """
        self._check_usable()
        if not self._has_reset:
            raise RuntimeError("call reset() before the first step()")
        a_d, a_c = np.asarray(a_d), np.asarray(a_c, np.float32)
        want = ((self.num_envs,), (self.num_envs, self.action_dim))
        if (a_d.shape, a_c.shape) != want:
            raise ValueError(f"need a_d and a_c of shapes {want}, got {a_d.shape} and {a_c.shape}")
        if a_d.dtype.kind not in "iu":  # a float a_d (a NaN read as -2**63, 1.7 as 1) is a caller's bug: named
            whole = np.isfinite(a_d) & (a_d == np.round(a_d)) if a_d.dtype.kind == "f" else np.zeros(a_d.shape, bool)
            if not whole.all():
                example = a_d[~whole].flat[0].item()
                raise ValueError(f"a_d must hold integer options, got {a_d.dtype} values such as {example!r}")
            a_d = a_d.astype(np.int64)
        arrays = self._arrays
        arrays["a_d"][:], arrays["a_c"][:] = a_d, a_c
        with self._guard("step"):
            if self._runner is not None:
                episodes, restarted, recorded = self._runner.step(arrays), [], self._runner.take_recorded()
            else:
                replies, restarted = self._command("step", [None] * len(self._workers))
                episodes = [episode for reply in replies if reply for episode in reply[0]]
                recorded = [item for reply in replies if reply for item in reply[1]]
                # a restarted env's row holds its fresh reset; mark the cut as a truncation (class docstring)
                arrays["reward"][restarted] = 0.0
                arrays["terminated"][restarted] = False
                arrays["truncated"][restarted] = True
                arrays["final_obs"][restarted] = self._last_obs[restarted]
        obs = arrays["obs"].copy()
        self._last_obs = obs.copy()
        info = {
            "action_mask": arrays["action_mask"].copy(),
            "final_obs": arrays["final_obs"].copy(),
            "episodes": sorted(episodes, key=lambda item: item[0]),
            "restarted": restarted,
        }
        if self._recording:
            info["recorded"] = recorded
        return obs, arrays["reward"].copy(), arrays["terminated"].copy(), arrays["truncated"].copy(), info

    def record(self, indices) -> None:
        """Keep the full step infos of envs `indices` (others: none) from the next call on: reset's and step's info
        then hold "recorded", [(env index, the env's info)] in the order they happened (a step that ends an
        episode adds the next episode's reset info after it). For replays; a restarted worker records nothing."""
        self._check_usable()
        indices = sorted({int(i) for i in indices})
        if any(not 0 <= i < self.num_envs for i in indices):
            raise ValueError(f"record: env indices must lie in [0, {self.num_envs}), got {indices}")
        with self._guard("record"):
            if self._runner is not None:
                self._runner.record = set(indices)
            else:
                self._command("record", [indices] * len(self._workers))
        self._recording = bool(indices)

    def close(self) -> None:
        """Stop the workers (terminating stragglers), close the envs and unlink the shared memory; idempotent."""
        self._broken = self._broken or "the pool is closed"
        self._arrays = {}  # drop the views into the shared block before it is closed
        self._finalizer()

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _check_usable(self) -> None:
        if self._broken:
            raise RuntimeError(f"the pool cannot be used: {self._broken}")

    @contextlib.contextmanager
    def _guard(self, what: str):
        """Mark the pool unusable if anything escapes `what`: a half-done call leaves the envs out of step."""
        try:
            yield
        except BaseException as error:
            self._broken = f"{what} raised {type(error).__name__}: {next(iter(str(error).splitlines()), '')}"
            raise

    def _start(self, first: int, count: int, seeds: list[int] | None = None) -> _Worker:
        parent_conn, child_conn = self._ctx.Pipe()
        args = (child_conn, self.env_fn, self._shm.name, self._layout, first, count, seeds)
        process = self._ctx.Process(target=worker_main, args=args, daemon=True, name=f"EnvPool-envs-{first}")
        try:
            with _hidden_main():
                process.start()
        except (pickle.PicklingError, AttributeError, TypeError) as error:
            parent_conn.close()
            raise TypeError(f"env_fn must be picklable, from a module other than __main__: {error}") from error
        child_conn.close()  # so a dead worker reads as EOF on the parent's end
        return _Worker(process, parent_conn, first, count)

    def _command(self, command: str, payloads: list) -> tuple[list, list[int]]:
        """Send `command` to every worker, collect the replies, restart the dead. -> (replies, restarted envs)."""
        for worker, payload in zip(self._workers, payloads, strict=True):
            with contextlib.suppress(OSError):  # a dead worker: _wait sees its sentinel
                worker.conn.send((command, payload))
        replies, dead = self._wait(list(range(len(self._workers))), self.timeout_s, command)
        return replies, self._restart(dead)

    def _restart(self, dead: list[int]) -> list[int]:
        """Replace the dead workers by fresh ones (the class docstring's seeds); -> the env indices restarted."""
        restarted = []
        for index in dead:
            old = self._workers[index]
            self._retire(old)
            envs = range(old.first, old.first + old.count)
            # fresh envs need a seed; a new one per restart so that a restart does not replay the first episodes
            seeds = [self.seed + i + self.num_envs * (old.restarts + 1) for i in envs]
            self._workers[index] = self._start(old.first, old.count, seeds)
            self._workers[index].restarts = old.restarts + 1
            if self._wait([index], self.start_timeout_s, "restart")[1]:
                raise RuntimeError(f"{self._describe(index)} died again while restarting{self._restart_hint}")
            restarted.extend(envs)
        return restarted

    _restart_hint = "; see its stderr"  # where a worker that died again left its reason

    def _retire(self, worker: _Worker) -> None:
        """Release a dead worker before its replacement starts: reap the process, close its pipe end."""
        worker.process.join(0.1)
        worker.conn.close()

    def _wait(self, indices: list[int], timeout_s: float, what: str) -> tuple[list, list[int]]:
        """Wait for one reply from each worker in `indices`. -> (replies by worker, None where dead; dead workers)."""
        replies: list = [None] * len(self._workers)
        pending, dead = set(indices), []
        deadline = time.monotonic() + timeout_s
        while pending:
            remaining = deadline - time.monotonic()
            waitables = [self._workers[i].conn for i in pending] + [self._workers[i].process.sentinel for i in pending]
            ready = connection.wait(waitables, timeout=max(0.0, remaining)) if remaining > 0 else []
            if not ready:
                self._polite[0] = False  # the worker may be stuck in an env call: close() terminates it at once
                names = ", ".join(self._describe(i) for i in sorted(pending))
                raise PoolTimeoutError(f"no answer to {what!r} within {timeout_s:g} s from {names}")
            for i in list(pending):
                worker = self._workers[i]
                if worker.conn not in ready and worker.process.sentinel not in ready:
                    continue
                pending.discard(i)
                try:
                    # a worker may answer and exit at once: read its pipe before believing the sentinel
                    status, payload = worker.conn.recv() if worker.conn.poll() else ("dead", None)
                except (EOFError, OSError):
                    status, payload = "dead", None
                if status == "error":
                    raise WorkerError(*payload)
                if status == "dead":
                    dead.append(i)
                else:
                    replies[i] = payload
        return replies, sorted(dead)

    def _describe(self, index: int) -> str:
        worker = self._workers[index]
        code = "" if worker.process.exitcode is None else f", exit code {worker.process.exitcode}"
        return (
            f"worker {index} (pid {worker.process.pid}, envs {worker.first}..{worker.first + worker.count - 1}{code})"
        )


def default_num_workers(num_envs: int) -> int:
    """One worker per core when there are at least two, else in-process (0).

    Measured by benchmarks/aircombat_throughput.py on 2 cores (benchmarks/README.md): 2 workers x 4 envs
    stepped 1.38x the agent steps/s of one in-process batch of 8, 1 worker 0.87x, 4 workers 1.02x.
    """
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 0 if cores < 2 else min(cores, num_envs)
