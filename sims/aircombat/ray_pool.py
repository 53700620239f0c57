"""The env pool's Ray backend: its workers as Ray actors on a cluster's CPUs, so one learner steps many machines'
JSBSim envs (`make_pool(..., backend="ray")`).

Same API, seeds, auto-reset, restart and timeout guarantees as `pool.EnvPool` (whose parent logic it reuses): env i
is first reset with `seed + i`; an actor that dies (its node lost, `ray.kill`, a crash) is replaced by a fresh one
whose envs reset with `seed + i + num_envs * r` on its r-th restart, listed in info["restarted"] with the cut
marked as a truncation; each wait on the actors is bounded by `timeout_s`, building them by `start_timeout_s`.
The transport differs: no shared memory between machines, so each call sends an actor its block of actions and
the actor returns its block of outputs (a few kB per step for 8 envs). An actor imports numpy, pool_worker, this
module and env_fn's module, never JAX.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from sims.aircombat.pool import EnvPool, PoolTimeoutError, _Worker
from sims.aircombat.pool_worker import EnvRunner, Layout, WorkerError, layout_nbytes, layout_views

OUTPUTS = ("obs", "final_obs", "reward", "terminated", "truncated", "action_mask")  # what the envs write


class EnvActor:
    """Envs `first .. first + count - 1` in a Ray actor, on arrays of the pool's layout of its own."""

    def __init__(self, env_fn, layout: Layout, first: int, count: int, seeds: list[int] | None):
        self.rows = slice(first, first + count)
        self.arrays = layout_views(bytearray(layout_nbytes(layout)), layout)
        self.error = None
        try:
            self.runner = EnvRunner(env_fn, first, count)
            if seeds is not None:
                self.runner.reset(self.arrays, seeds)
        except WorkerError as error:
            self.error = (error.env_index, error.traceback_text)

    def ready(self):
        """("ok", (pid, its output rows)) once the envs are built, ("error", (env index, traceback)) if one raised."""
        return ("error", self.error) if self.error else ("ok", (os.getpid(), self._outputs()))

    def command(self, command: str, payload):
        """EnvPool's worker commands: "record" (env indices), "reset" (seeds or None), "step" ((a_d, a_c) rows).
        -> ("ok", (reply, recorded infos, output rows)) or ("error", (env index, traceback))."""
        try:
            if command == "record":
                self.runner.record = set(payload)
                return "ok", None
            if command == "reset":
                reply = self.runner.reset(self.arrays, payload)
            else:
                self.arrays["a_d"][self.rows], self.arrays["a_c"][self.rows] = payload
                reply = self.runner.step(self.arrays)
            return "ok", (reply, self.runner.take_recorded(), self._outputs())
        except WorkerError as error:
            return "error", (error.env_index, error.traceback_text)

    def close(self) -> None:
        if self.error is None:
            self.runner.close()

    def _outputs(self) -> dict[str, np.ndarray]:
        return {name: self.arrays[name][self.rows].copy() for name in OUTPUTS}


class _ActorProcess:
    """What `pool._shutdown` and `EnvPool._describe` use of a worker process, for an actor."""

    def __init__(self, actor, pid: int):
        self.actor, self.pid, self.exitcode, self.alive = actor, pid, None, True

    def join(self, timeout: float | None = None) -> None:
        pass

    def is_alive(self) -> bool:
        return self.alive

    def terminate(self) -> None:
        import ray

        ray.kill(self.actor, no_restart=True)
        self.alive = False

    kill = terminate


class _ActorConn:
    """The pipe end `pool._shutdown` talks to: "close" closes the actor's envs (best effort, not awaited)."""

    def __init__(self, actor):
        self.actor = actor

    def send(self, message) -> None:
        if message[0] == "close":
            self.actor.close.remote()

    def close(self) -> None:
        pass


def default_num_actors(num_envs: int) -> int:
    """One actor per CPU of the cluster this process joined (a fresh local one if none), at most num_envs."""
    import ray

    if not ray.is_initialized():
        ray.init()
    return max(1, min(num_envs, int(ray.cluster_resources().get("CPU", 1))))


class RayEnvPool(EnvPool):
    """`EnvPool` whose `num_workers` workers are Ray actors (num_cpus_per_worker CPUs each); see the module
    docstring. Needs num_workers >= 1; joins a fresh local Ray instance if this process joined none."""

    def __init__(
        self,
        env_fn,
        num_envs: int,
        num_workers: int = 1,
        seed: int = 0,
        timeout_s: float = 60.0,
        start_timeout_s: float = 120.0,
        num_cpus_per_worker: float = 1.0,
    ):
        import ray

        if num_workers < 1:
            raise ValueError(f"the Ray backend needs num_workers >= 1 actors, got {num_workers}")
        if not ray.is_initialized():
            ray.init()
        self._actor_class = ray.remote(EnvActor).options(num_cpus=num_cpus_per_worker, max_restarts=0)
        super().__init__(env_fn, num_envs, num_workers, seed, timeout_s, start_timeout_s)

    def _open_transport(self, nbytes: int) -> dict[str, np.ndarray]:
        return layout_views(bytearray(nbytes), self._layout)

    def _start(self, first: int, count: int, seeds: list[int] | None = None) -> _Worker:
        actor = self._actor_class.remote(self.env_fn, self._layout, first, count, seeds)
        worker = _Worker(_ActorProcess(actor, -1), _ActorConn(actor), first, count)
        worker.ready = actor.ready.remote()  # awaited by _wait(..., "start") / "restart"
        return worker

    def _wait(self, indices: list[int], timeout_s: float, what: str) -> tuple[list, list[int]]:
        """Await the actors' start (`_start`'s ready call): their pids and rows. -> (replies, dead actors)."""
        replies, dead = self._gather(indices, [self._workers[i].ready for i in indices], timeout_s, what)
        for i in indices:
            if replies[i] is not None:
                self._workers[i].process.pid, rows = replies[i]
                self._write_rows(self._workers[i], rows)
        return replies, dead

    def _command(self, command: str, payloads: list) -> tuple[list, list[int]]:
        if command == "step":
            payloads = [
                (
                    self._arrays["a_d"][w.first : w.first + w.count].copy(),
                    self._arrays["a_c"][w.first : w.first + w.count].copy(),
                )
                for w in self._workers
            ]
        refs = [w.process.actor.command.remote(command, p) for w, p in zip(self._workers, payloads, strict=True)]
        indices = list(range(len(self._workers)))
        replies, dead = self._gather(indices, refs, self.timeout_s, command)
        for i, reply in enumerate(replies):
            if reply is not None:
                self._write_rows(self._workers[i], reply[2])
        restarted = self._restart(dead)
        return [None if r is None else r[:2] for r in replies], restarted

    _restart_hint = ""  # an actor's stderr is in Ray's logs, not this process's

    def _retire(self, worker: _Worker) -> None:
        worker.process.terminate()  # make sure Ray does not keep the lost actor around

    def _gather(self, indices: list[int], refs: list, timeout_s: float, what: str) -> tuple[list, list[int]]:
        """ray.get of one call per actor in `indices`: (payloads by worker, None where dead; dead workers)."""
        import ray

        _, late = ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
        if late:
            self._polite[0] = False
            names = ", ".join(self._describe(i) for i, ref in zip(indices, refs, strict=True) if ref in late)
            raise PoolTimeoutError(f"no answer to {what!r} within {timeout_s:g} s from {names}")
        replies: list[Any] = [None] * len(self._workers)
        dead = []
        for i, ref in zip(indices, refs, strict=True):
            try:
                status, payload = ray.get(ref)
            except ray.exceptions.RayActorError:
                dead.append(i)
                continue
            if status == "error":
                raise WorkerError(*payload)
            replies[i] = payload
        return replies, sorted(dead)

    def _write_rows(self, worker: _Worker, rows: dict[str, np.ndarray]) -> None:
        for name, value in rows.items():
            self._arrays[name][worker.first : worker.first + worker.count] = value

    def _describe(self, index: int) -> str:
        worker = self._workers[index]
        return f"actor {index} (pid {worker.process.pid}, envs {worker.first}..{worker.first + worker.count - 1})"
