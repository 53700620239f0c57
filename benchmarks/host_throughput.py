"""Driver 2 (tart_jax/host_driver.py) on the air-combat JSBSim pool: training env-steps/s against the pool
stepping alone, the time per env step split into env, policy and learn, and a two-half overlap prototype.

    python benchmarks/host_throughput.py [--quick] [--scenario medium] [--num-envs 8] [--workers 2]
        [--algorithms tart hppo] [--rollout-steps 32] [--reps 3] [--out benchmarks/results/host_throughput.json]

One process (the pools' workers are processes of their own). Per algorithm, after one warm-up of each timed
thing (compilation), `--reps` rounds, each of:
1. pool alone: env-steps/s of `rollout_steps` bare `pool.step` calls with random actions drawn once from seed
   0 (a_d uniform over the options, the env masks invalid ones; a_c uniform in [0.35, 0.65]^4, as in
   aircombat_throughput.py), on a pool of its own with the same envs and workers as the training pool; and
   the same bare pool replaying the actions driver 2 took in that round's update (what the policy's actions,
   rather than the JAX process beside the workers, cost the env); episode ends are counted in all three;
2. driver 2: env-steps/s of one whole `make_host_train(config, host_env).update` call (num_envs x
   rollout_steps env steps, blocked until ready); the host env is wrapped in a proxy that adds up the wall
   time of its `step` calls, so the update splits into env and the rest (policy + learn);
3. the split: the same update rebuilt from `ppo.make_parts` as host_driver builds it (jit(decide), jit(record),
   jit(learn), jit(stack), its SeedBatch keys and info filtering), continuing from the driver's learner and
   carry on the same pool, timed by phase: env = the host env's step calls, policy = the rest of the rollout
   loop (decide, device_get of the actions, the per-step keys, record; blocked at the loop's end), learn =
   stack + learn, blocked until ready. Reported in microseconds per env step, and as shares.
4. overlap prototype (here only, not in the trainer): two pools of num_envs / 2 envs (workers / 2 workers
   each), a policy from `ppo.make_parts` for num_envs / 2 envs, and a thread pool that steps one half while the
   main thread runs decide for the other (`pool.step` waits on worker pipes, releasing the GIL); its rollout
   env-steps/s (decide + step + record, no learn) against the synchronous rollout of the full-batch policy on
   the training pool of num_envs envs.

Every figure is the median of the rounds, min-max in brackets. The JSON (atomic) holds every timed call,
the resolved TrainConfig and the machine; a markdown snippet for benchmarks/README.md is printed at the end.
"""

from __future__ import annotations

import os

# XLA:CPU's concurrency-optimized scheduler can deadlock on training graphs (experiments/__init__.py); a
# user's XLA_FLAGS wins. It must be set before jax is imported.
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

import argparse
import contextlib
import dataclasses
import importlib.metadata
import pathlib
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

ROOT = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from common import machine_info, summary, timed, write_json  # noqa: E402
from host_report import PHASES, print_readme, print_report  # noqa: E402

from sims.aircombat.host_env import PoolHostEnv, make_host_env  # noqa: E402
from sims.aircombat.pool import default_num_workers  # noqa: E402
from sims.aircombat.pools import make_pool  # noqa: E402
from tart_jax import ppo  # noqa: E402
from tart_jax.config import ALGORITHMS, TrainConfig, config_for  # noqa: E402
from tart_jax.host_driver import INFO_ARRAYS, SeedBatch, make_host_train  # noqa: E402

QUICK_NETWORK = dict(num_epochs=1, state_dim=32, hidden=32, code_dim=16, num_codes=8)  # --quick: tiny sizes


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line (see the module docstring); --quick: 4 envs, T = 8, 2 rounds, tiny networks, 1 epoch."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="4 envs, T = 8, 2 rounds, tiny networks: a smoke run")
    parser.add_argument("--scenario", default="medium", help="easy | medium | hard")
    parser.add_argument("--num-envs", type=int, default=8, help="envs of the training pool (even: two halves)")
    parser.add_argument("--workers", type=int, default=None, help="pool workers (default: default_num_workers)")
    parser.add_argument("--algorithms", nargs="+", default=["tart"], choices=list(ALGORITHMS))
    parser.add_argument("--rollout-steps", type=int, default=32, help="T: env steps per env per update")
    parser.add_argument("--reps", type=int, default=3, help="timed rounds after the warm-up (the median is reported)")
    parser.add_argument("--out", default=str(ROOT / "results" / "host_throughput.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.num_envs, args.rollout_steps, args.reps = 4, 8, 2
    if args.num_envs < 2 or args.num_envs % 2:
        parser.error(f"--num-envs must be even and >= 2 (the overlap splits it in halves), got {args.num_envs}")
    if args.workers is None:
        args.workers = default_num_workers(args.num_envs)
    if not 0 <= args.workers <= args.num_envs:
        parser.error(f"need 0 <= --workers <= --num-envs, got {args.workers}")
    args.half_workers = min(args.num_envs // 2, max(1, args.workers // 2)) if args.workers else 0
    return args


def train_config(algo: str, args: argparse.Namespace) -> TrainConfig:
    """The trainer's default config of `algo` at the benchmark's envs and T, 2 minibatches where they divide."""
    overrides = dict(num_envs=args.num_envs, rollout_steps=args.rollout_steps) | (QUICK_NETWORK if args.quick else {})
    for minibatches in (2, 1):
        with contextlib.suppress(ValueError):
            return config_for(algo, num_minibatches=minibatches, **overrides)
    return config_for(algo, num_minibatches=1, **overrides)  # raises the config's own error


class TimedHostEnv:
    """A host env (same spec, num_envs, reset, step) that adds the wall time of its step calls to `seconds`
    and keeps, by reference, each step's actions and done flags (for the replay and the episode-end count)."""

    def __init__(self, env):
        self.env, self.spec, self.num_envs = env, env.spec, env.num_envs
        self.seconds, self.actions, self.dones = 0.0, [], []

    def reset(self, keys=None):
        return self.env.reset(keys)

    def step(self, keys, action):
        start = time.perf_counter()
        outputs = self.env.step(keys, action)
        self.seconds += time.perf_counter() - start
        self.actions.append(action)
        self.dones.append(outputs[2:4])
        return outputs

    def take(self) -> tuple[float, int, list]:
        """(step seconds, episode ends, the actions) since the last take()."""
        taken = self.seconds, episode_ends(self.dones), self.actions
        self.seconds, self.actions, self.dones = 0.0, [], []
        return taken


def episode_ends(dones: list) -> int:
    """The number of (terminated | truncated) flags set in a list of (terminated, truncated) pairs."""
    return int(sum(np.count_nonzero(np.asarray(a) | np.asarray(b)) for a, b in dones))


def env_step(env, batch: SeedBatch, step_key, decision: dict):
    """host_driver's step of the env: numpy actions, per-env keys, restarts as truncations, the info it reads."""
    action = batch.to_env(jax.device_get((decision["option"], decision["continuous"])))
    return env.step(batch.env_keys(step_key), action)


def filtered(outputs) -> tuple:
    """(obs, reward, terminated, truncated, info) as host_driver hands them to record (no seeds: flat batch)."""
    obs, reward, terminated, truncated, info = outputs
    truncated = np.asarray(truncated) | np.asarray(info.get("restarted", False))
    info = {"final_obs": info["final_obs"], **{name: info[name] for name in INFO_ARRAYS if name in info}}
    return obs, reward, terminated, truncated, info


class Rollouts:
    """host_driver's jitted pieces for `config` on `host_env`: its rollout loop, its learn, and the overlap."""

    def __init__(self, config: TrainConfig, host_env):
        self.config, self.env = config, host_env
        self.parts = ppo.make_parts(config, host_env, None)
        self.decide, self.record, self.learn = map(jax.jit, (self.parts.decide, self.parts.record, self.parts.learn))
        self.init_from_obs = jax.jit(self.parts.init_from_obs)
        self.batch = SeedBatch(None, config.num_envs)
        self.stack = self.batch.stack  # the driver's own jitted stack

    def carry(self, key: jax.Array, env) -> ppo.RolloutCarry:
        """A fresh carry on `env`, which is reset (host_driver's init; the params it also makes are dropped)."""
        init_key, reset_key, key = self.parts.start(key)
        return self.init_from_obs(init_key, key, env.reset(self.batch.env_keys(reset_key)))[1]

    def rollout(self, params, carry, env=None):
        """T steps of host_driver's loop on `env` (default: this env); blocked on the carry and transitions."""
        env = self.env if env is None else env
        transitions = []
        for _ in range(self.config.rollout_steps):
            carry, decision, step_key = self.decide(params, carry)
            outputs = filtered(env_step(env, self.batch, step_key, decision))
            carry, transition = self.record(params, carry, decision, *outputs)
            transitions.append(transition)
        return jax.block_until_ready((carry, transitions))

    def split_update(self, learner: ppo.Learner, carry: ppo.RolloutCarry):
        """host_driver's update timed by phase (the env must be a TimedHostEnv) -> learner, carry, seconds."""
        self.env.take()
        start = time.perf_counter()
        carry, transitions = self.rollout(learner.params, carry)
        rollout_s = time.perf_counter() - start
        env_s = self.env.take()[0]
        start = time.perf_counter()
        learner, carry, _ = jax.block_until_ready(self.learn(learner, carry, self.stack(transitions)))
        learn_s = time.perf_counter() - start
        seconds = {"env": env_s, "policy": rollout_s - env_s, "learn": learn_s, "total": rollout_s + learn_s}
        return learner, carry, seconds

    def overlapped(self, params, carries: list, envs: list, executor: ThreadPoolExecutor) -> list:
        """T steps of both halves, one half's env step in a thread while the main thread decides for the other.

        This object's policy is the half-batch one; envs are the two halves' host envs. Slot j decides for half
        j % 2 (its previous step was recorded in slot j - 1), submits its step, then records the other half's.
        """
        pending: list = [None, None]
        transitions: list = [[], []]

        def finish(half: int) -> None:
            future, decision = pending[half]
            pending[half] = None
            outputs = filtered(future.result())
            carries[half], transition = self.record(params, carries[half], decision, *outputs)
            transitions[half].append(transition)

        for slot in range(2 * self.config.rollout_steps):
            half = slot % 2
            carries[half], decision, step_key = self.decide(params, carries[half])
            action = jax.device_get((decision["option"], decision["continuous"]))
            keys = self.batch.env_keys(step_key)
            pending[half] = (executor.submit(envs[half].step, keys, action), decision)
            if pending[1 - half] is not None:
                finish(1 - half)
        for half in (0, 1):
            if pending[half] is not None:
                finish(half)
        return jax.block_until_ready((carries, transitions))[0]


def bench_algorithm(algo: str, args: argparse.Namespace, pools: dict) -> dict:
    """Figures 1-4 of one algorithm on the shared pools (module docstring)."""
    config = train_config(algo, args)
    n, steps = config.num_envs, config.num_envs * config.rollout_steps
    env = TimedHostEnv(pools["train"])
    trainer = make_host_train(config, env)
    full = Rollouts(config, env)
    half_config = dataclasses.replace(config, num_envs=n // 2, num_minibatches=1).validate()
    half = Rollouts(half_config, pools["half"][0])
    alone = pools["alone"]
    num_options = int(alone.single_action_space[0].n)
    rng = np.random.default_rng(0)
    a_d = rng.integers(0, num_options, (config.rollout_steps, n))
    a_c = rng.uniform(0.35, 0.65, (config.rollout_steps, n, alone.action_dim)).astype(np.float32)
    random_actions = list(zip(a_d, a_c, strict=True))
    alone.reset()

    def pool_alone(actions: list) -> tuple[float, int]:
        """Seconds of one bare pool.step per action pair, and the episodes that ended."""
        dones = []
        start = time.perf_counter()
        for option, continuous in actions:
            dones.append(alone.step(option, continuous)[2:4])
        return time.perf_counter() - start, episode_ends(dones)

    learner, carry = jax.block_until_ready(trainer.init(jax.random.PRNGKey(0)))
    half_carries = [half.carry(jax.random.PRNGKey(10 + h), pools["half"][h]) for h in (0, 1)]
    names = (
        "pool_alone_s",
        "pool_alone_ends",
        "driver_s",
        "driver_env_s",
        "driver_ends",
        "pool_replay_s",
        "pool_replay_ends",
        "split_s",
        "rollout_sync_s",
        "rollout_overlap_s",
    )
    record: dict = {name: [] for name in names}
    first: dict = {}
    with ThreadPoolExecutor(max_workers=2) as executor:
        for round_ in range(args.reps + 1):  # round 0: the warm-up (compilation), not reported
            seconds = dict(zip(("pool_alone_s", "pool_alone_ends"), pool_alone(random_actions), strict=True))
            env.take()
            seconds["driver_s"], (learner, carry, _) = timed(trainer.update, learner, carry)
            seconds["driver_env_s"], seconds["driver_ends"], policy_actions = env.take()
            # the driver's own actions replayed on the bare pool: the actions' share of the env's cost
            seconds["pool_replay_s"], seconds["pool_replay_ends"] = pool_alone(policy_actions)
            start = time.perf_counter()
            learner, carry, seconds["split_s"] = full.split_update(learner, carry)
            split_wall = time.perf_counter() - start
            seconds["rollout_sync_s"], (carry, _) = timed(full.rollout, learner.params, carry, env.env)
            seconds["rollout_overlap_s"], half_carries = timed(
                half.overlapped, learner.params, half_carries, pools["half"], executor
            )
            if round_ == 0:
                first = seconds | {"split_wall_s": split_wall}
                continue
            for name, value in seconds.items():
                record[name].append(value)
            print(
                f"{algo} round {round_}: driver 2 {steps / seconds['driver_s']:.0f} env-steps/s, pool alone "
                f"{steps / seconds['pool_alone_s']:.0f}",
                flush=True,
            )
    rate = lambda key: summary([steps / s for s in record[key]])  # noqa: E731
    split = {phase: summary([s[phase] / steps * 1e6 for s in record["split_s"]]) for phase in (*PHASES, "total")}
    shares = {phase: summary([s[phase] / s["total"] for s in record["split_s"]]) for phase in PHASES}
    result = {
        "config": dataclasses.asdict(config),
        "env_steps_per_update": steps,
        "pool_alone": rate("pool_alone_s"),
        "pool_alone_policy_actions": rate("pool_replay_s"),
        "episode_ends_per_1000_env_steps": {
            name: 1000 * sum(record[f"{name}_ends"]) / (steps * args.reps)
            for name in ("pool_alone", "pool_replay", "driver")
        },
        "driver": rate("driver_s"),
        "driver_env_share": summary([e / s for e, s in zip(record["driver_env_s"], record["driver_s"], strict=True)]),
        "split_update": summary([steps / s["total"] for s in record["split_s"]]),
        "split_us_per_env_step": split,
        "split_shares": shares,
        "rollout_sync": rate("rollout_sync_s"),
        "rollout_overlap": rate("rollout_overlap_s"),
        "first_round_s": first,
        "compile_s": {
            "driver": first["driver_s"] - statistics.median(record["driver_s"]),
            "split": first["split_wall_s"] - statistics.median(s["total"] for s in record["split_s"]),
        },
        "seconds": record,
    }
    result["driver_over_pool_alone"] = result["driver"]["median"] / result["pool_alone"]["median"]
    result["overlap_over_sync"] = result["rollout_overlap"]["median"] / result["rollout_sync"]["median"]
    return result


def main() -> None:
    args = parse_args()
    wall = time.perf_counter()
    machine = machine_info() | {"load_average_start": round(os.getloadavg()[0], 2)}
    try:
        machine["jsbsim_version"] = importlib.metadata.version("jsbsim")
    except importlib.metadata.PackageNotFoundError:
        machine["jsbsim_version"] = "unknown"
    half = args.num_envs // 2
    with contextlib.ExitStack() as stack:
        pools = {
            "train": stack.enter_context(make_host_env(args.scenario, args.num_envs, args.workers, seed=0)),
            "alone": stack.enter_context(make_pool(args.scenario, args.num_envs, args.workers, seed=0)),
            "half": [
                stack.enter_context(PoolHostEnv(make_pool(args.scenario, half, args.half_workers, seed=s)))
                for s in (0, half)
            ],
        }
        results = {algo: bench_algorithm(algo, args, pools) for algo in args.algorithms}
    wall_s = time.perf_counter() - wall
    machine["load_average_end"] = round(os.getloadavg()[0], 2)
    print_report(machine, args, results)
    print_readme(machine, args, results, wall_s)
    settings = {k: v for k, v in vars(args).items() if k != "out"}
    write_json(pathlib.Path(args.out), {"machine": machine, "settings": settings, "results": results})
    print(f"wall time {wall_s:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
