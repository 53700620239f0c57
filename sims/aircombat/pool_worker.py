"""The worker side of `pool.EnvPool`: the shared-memory layout, the runner of a block of envs, and the loop a
worker process runs. Imported by the parent too (in-process mode runs the same `EnvRunner`); a spawned worker
imports numpy, this module and env_fn's module only, never JAX.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable
from multiprocessing.shared_memory import SharedMemory
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import gymnasium

Layout = dict[str, tuple[tuple[int, ...], str]]


class WorkerError(RuntimeError):
    """An env raised (in a worker or in-process); `env_index` names it and the message holds its traceback."""

    def __init__(self, env_index: int, traceback_text: str):
        super().__init__(f"env {env_index} of the pool raised:\n{traceback_text}")
        self.env_index = env_index
        self.traceback_text = traceback_text


def layout_nbytes(layout: Layout) -> int:
    """The size of a buffer holding the arrays of `layout`, each padded to 8 bytes (the layout `layout_views` uses)."""
    return sum((int(np.prod(shape)) * np.dtype(dtype).itemsize + 7) // 8 * 8 for shape, dtype in layout.values())


def layout_views(buffer: Any, layout: Layout) -> dict[str, np.ndarray]:
    """The named arrays of `layout` as views into `buffer` (shared memory, or a bytearray in-process)."""
    arrays, offset = {}, 0
    for name, (shape, dtype) in layout.items():
        arrays[name] = np.ndarray(shape, dtype, buffer=buffer, offset=offset)
        offset += (arrays[name].nbytes + 7) // 8 * 8
    return arrays


@contextlib.contextmanager
def blame(index: int):
    """Re-raise any exception of the block as a WorkerError naming env `index`."""
    try:
        yield
    except Exception as exc:
        raise WorkerError(index, traceback.format_exc()) from exc


class EnvRunner:
    """Envs `first .. first + count - 1` of the pool; reads actions from and writes outputs to the pool arrays."""

    def __init__(self, env_fn: Callable[[], gymnasium.Env], first: int, count: int):
        self.first = first
        self.record: set[int] = set()  # env indices whose step infos are kept (replays)
        self.recorded: list[tuple[int, dict]] = []  # (env index, info) of those envs since `take_recorded`
        self.envs = []
        for index in range(first, first + count):
            with blame(index):
                self.envs.append(env_fn())

    def reset(self, arrays: dict[str, np.ndarray], seeds: list[int] | None) -> None:
        """Reset every env (seeds[k] for env first + k, or each env's own RNG when None)."""
        for k, env in enumerate(self.envs):
            with blame(self.first + k):
                obs, info = env.reset(seed=None if seeds is None else seeds[k])
                write_first(arrays, self.first + k, obs, info)
                self._keep(self.first + k, info)

    def step(self, arrays: dict[str, np.ndarray]) -> list[tuple[int, dict]]:
        """Step each env with its row of a_d / a_c, auto-resetting. -> [(env_index, info["episode"])] of the ended."""
        episodes = []
        for k, env in enumerate(self.envs):
            index = self.first + k
            with blame(index):
                # copy: an env may keep the action, and the shared row is overwritten next step
                action = (int(arrays["a_d"][index]), arrays["a_c"][index].copy())
                obs, reward, terminated, truncated, info = env.step(action)
                arrays["final_obs"][index] = np.asarray(obs, np.float32).reshape(-1)
                arrays["reward"][index] = reward
                arrays["terminated"][index] = terminated
                arrays["truncated"][index] = truncated
                self._keep(index, info)
                if terminated or truncated:
                    episodes.append((index, dict(info.get("episode", {}))))
                    obs, info = env.reset()
                    self._keep(index, info)  # the next episode's first info
                write_first(arrays, index, obs, info)
        return episodes

    def _keep(self, index: int, info: dict) -> None:
        if index in self.record:
            self.recorded.append((index, info))

    def take_recorded(self) -> list[tuple[int, dict]]:
        """The kept (env index, info) pairs since the last call, in the order they happened."""
        recorded, self.recorded = self.recorded, []
        return recorded

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()


def write_first(arrays: dict[str, np.ndarray], index: int, obs: np.ndarray, info: dict) -> None:
    arrays["obs"][index] = np.asarray(obs, np.float32).reshape(-1)
    # all actions allowed when an env publishes no mask: the pool stays usable for plain gymnasium envs
    arrays["action_mask"][index] = info["action_mask"] if "action_mask" in info else True


def worker_main(conn, env_fn, shm_name: str, layout: Layout, first: int, count: int, seeds: list | None) -> None:
    """A worker's loop: build its envs (and reset them with `seeds` after a restart), then answer commands."""
    shm = SharedMemory(name=shm_name)
    arrays = layout_views(shm.buf, layout)
    runner = None
    try:
        runner = EnvRunner(env_fn, first, count)
        if seeds is not None:
            runner.reset(arrays, seeds)
        conn.send(("ok", None))
        while True:
            command, payload = conn.recv()
            if command == "close":
                break
            if command == "record":
                runner.record = set(payload)
                conn.send(("ok", None))
                continue
            reply = runner.reset(arrays, payload) if command == "reset" else runner.step(arrays)
            conn.send(("ok", (reply, runner.take_recorded())))
    except WorkerError as error:
        conn.send(("error", (error.env_index, error.traceback_text)))
    except (EOFError, KeyboardInterrupt):
        pass  # the parent is gone, or Ctrl-C reached the whole process group: the parent reports it
    finally:
        if runner is not None:
            runner.close()
        del arrays  # the views pin shm.buf; close() fails while they exist
        shm.close()
