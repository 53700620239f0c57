"""Training throughput of the on-device trainer (tart_jax/ppo.py) on the Easy maze, all in one run.

    python benchmarks/train_throughput.py [--quick] [--train-envs 256 1024 4096] [--loop-envs 16 256 1024]
        [--rollout-steps 32] [--envs-per-minibatch 16] [--chunk-env-steps 16384] [--reps 3] [--fused-steps 20]
        [--out benchmarks/results/train_throughput.json]

1. TART against H-PPO (same torso, heads and envs): env-steps/s of jit(update_chunk), median of `reps` chunks
   after a warm-up call, at each of --train-envs.
2. The fused update (ONE jitted step of grad(L_RL + lambda_NCE L_NCE + lambda_VQ L_VQ), optimizer.update and
   apply_updates) against three jitted single-term steps called one after another, on one minibatch of env
   columns cut from a real rollout (the trainer's way).
3. The on-device loop (update_chunk) against a host loop that dispatches jit(env_step) rollout_steps times,
   then jit(stack), jit(advantages), jit(epochs), jit(finish_update), at each of --loop-envs (TART).
4. Compile time (first call minus the median steady call) and peak memory: ru_maxrss growth over compile and
   run, the VmHWM growth of the steady calls alone, and the device's peak_bytes_in_use where it reports one.
5. Every algorithm of Table I (TART, H-PPO, PADDPG, P-DQN, MP-DQN, HyAR) at --algorithm-envs envs, same env and
   T: env-steps/s and gradient-steps/s of jit(update_chunk) (PPO: epochs x minibatches per update; off-policy:
   `gradient_steps` per update, learning from the first update; HyAR past its VAE warm-up).

Every (algo, num_envs) measurement runs in a fresh process (clean memory peaks, no shared compile state), TART
and H-PPO one after the other per size; figure 2 runs in the TART process of the smallest --loop-envs, which
has the rollout compiled. num_minibatches = num_envs / --envs-per-minibatch (default 16, the default config's
64 envs / 4), so a minibatch is the same T x 16 rows at every size: InfoNCE is quadratic in the minibatch, and
a fixed 4 minibatches would make its logits 32768 x 32768 at 4096 envs. TART's first 5 updates are its warm-up
stage (rl_weight = 0), which computes the same terms. One device, no forced host devices.
"""

from __future__ import annotations

import os

# XLA:CPU's concurrency-optimized scheduler can deadlock on training graphs (experiments/__init__.py); a
# user's XLA_FLAGS wins. It must be set before jax is imported.
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

import argparse
import dataclasses
import functools
import json
import pathlib
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import optax
from common import machine_info, proc_status_kib, reset_peak_rss, run_json, write_json
from train_report import print_algorithms, print_report, summarize

import envs_jax.maze as maze
from tart_jax import baselines, objective, ppo
from tart_jax.baselines import offpolicy
from tart_jax.config import TrainConfig, config_for

ROOT = pathlib.Path(__file__).resolve().parent
ALGORITHMS = ("tart", "hppo", "paddpg", "pdqn", "mpdqn", "hyar")
FORWARDED = ("difficulty", "rollout_steps", "envs_per_minibatch", "chunk_env_steps", "reps", "fused_steps")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line (see the module docstring); --quick shrinks every size and repeat count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="16 envs, T = 8, 2 repeats: checks the script runs")
    parser.add_argument("--difficulty", default="easy", choices=["easy", "medium", "hard"])
    parser.add_argument("--train-envs", nargs="+", type=int, default=[256, 1024, 4096], help="figure 1 sizes")
    parser.add_argument("--loop-envs", nargs="+", type=int, default=[16, 256, 1024], help="figure 3 sizes")
    parser.add_argument("--rollout-steps", type=int, default=32, help="T of every config")
    parser.add_argument("--envs-per-minibatch", type=int, default=16, help="env columns per minibatch")
    parser.add_argument("--chunk-env-steps", type=int, default=16384, help="updates_per_chunk ~ this / (B T)")
    parser.add_argument("--reps", type=int, default=3, help="timed calls after the warm-up call")
    parser.add_argument("--fused-steps", type=int, default=20, help="optimizer steps per timed call, figure 2")
    parser.add_argument("--algorithm-envs", type=int, default=64, help="figure 5: envs of every algorithm")
    parser.add_argument("--algorithms", nargs="*", default=list(ALGORITHMS), help="figure 5 algorithms")
    parser.add_argument("--algorithms-only", action="store_true", help="figure 5 alone (JSON: *_algorithms.json)")
    parser.add_argument("--out", default=str(ROOT / "results" / "train_throughput.json"))
    # internal: one (algo, num_envs) in a fresh process; FIGURES is "device", "device+host", "device+host+fused"
    # or "algorithm" (figure 5)
    parser.add_argument("--child", nargs=3, metavar=("ALGO", "NUM_ENVS", "FIGURES"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.train_envs, args.loop_envs, args.rollout_steps, args.chunk_env_steps = [16], [16], 8, 128
        args.reps, args.fused_steps, args.algorithm_envs = 2, 3, 16
    return args


def train_config(algo: str, num_envs: int, args: argparse.Namespace) -> TrainConfig:
    """The trainer's default config of `algo` with the benchmark's T, minibatching and chunk length."""
    return config_for(
        algo,
        num_envs=num_envs,
        rollout_steps=args.rollout_steps,
        num_minibatches=max(1, num_envs // args.envs_per_minibatch),
        updates_per_chunk=max(1, args.chunk_env_steps // (num_envs * args.rollout_steps)),
    )


def timed_call(step, state) -> tuple[float, object]:
    """step(state) -> (state, outputs): wall seconds of one call, blocked on all it returns; the new state."""
    start = time.perf_counter()
    state, _ = jax.block_until_ready(step(state))
    return time.perf_counter() - start, state


def time_calls(step, state, reps: int) -> tuple[float, list[float], object]:
    """Seconds of the first call (compile included) and of `reps` more calls of `step`; the last state."""
    seconds = []
    for _ in range(reps + 1):
        elapsed, state = timed_call(step, state)
        seconds.append(elapsed)
    return seconds[0], seconds[1:], state


def rate_summary(first: float, seconds: list[float], work: int, unit: str) -> dict:
    """Median, min and max of `work` / seconds, and the compile time first - median(seconds)."""
    rates = [work / s for s in seconds]
    return {
        f"{unit}_per_s": statistics.median(rates),
        f"{unit}_per_s_min": min(rates),
        f"{unit}_per_s_max": max(rates),
        "first_call_s": first,
        "call_s": seconds,
        "compile_s": first - statistics.median(seconds),
    }


def repeat(step, times: int):
    """step(state) -> (state, outputs) applied `times` times from the host; the last outputs."""

    def call(state):
        for _ in range(times):
            state, outputs = step(state)
        return state, outputs

    return call


def device_peak_bytes() -> int | None:
    """peak_bytes_in_use of the default device, where it reports memory stats (XLA:CPU does not)."""
    stats = jax.local_devices()[0].memory_stats()
    return None if not stats else stats.get("peak_bytes_in_use")


def make_host_loop(parts: ppo.TrainerParts, config: TrainConfig):
    """The host-loop counterpart of update_chunk, a host rollout (one jitted call per env step), jit(advantages)."""
    env_step, advantages, epochs, finish_update = map(
        jax.jit, (parts.env_step, parts.advantages, parts.epochs, parts.finish_update)
    )
    stack = jax.jit(lambda steps: jax.tree.map(lambda *x: jnp.stack(x), *steps))  # T x Transition -> (T, B, ...)

    def rollout(runner: ppo.RunnerState):
        steps = []
        for _ in range(config.rollout_steps):
            runner, transition = env_step(runner, None)
            steps.append(transition)
        return runner, stack(steps)

    def update(runner: ppo.RunnerState) -> tuple[ppo.RunnerState, None]:
        runner, trajectory = rollout(runner)
        learner, carry, _ = epochs(runner.learner, runner.carry, advantages(runner.carry, trajectory))
        return ppo.RunnerState(*finish_update(learner, carry, trajectory), runner.env_state), None

    return repeat(update, config.updates_per_chunk), rollout, advantages


def bench_child(algo: str, num_envs: int, figures: str, args: argparse.Namespace) -> dict:
    """Figures 1 and 4 of one (algo, num_envs) in this (fresh) process; 3 with "host", 2 with "fused"."""
    config = train_config(algo, num_envs, args)
    env, env_params = maze.make(args.difficulty)
    parts = ppo.make_parts(config, env, env_params)
    env_steps = config.num_envs * config.rollout_steps * config.updates_per_chunk  # per chunk
    rss_before_kib = proc_status_kib("VmRSS")
    runner = jax.jit(parts.init)(jax.random.key(0))
    update_chunk = jax.jit(parts.update_chunk)
    first, runner = timed_call(update_chunk, runner)  # the warm-up call: compile + one chunk
    rss_compile_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    steady_vmhwm = reset_peak_rss()
    rss_steady_before_kib = proc_status_kib("VmRSS")
    seconds = []
    for _ in range(args.reps):
        elapsed, runner = timed_call(update_chunk, runner)
        seconds.append(elapsed)
    result = {"algo": algo, "config": dataclasses.asdict(config), "env_steps_per_call": env_steps}
    result["device"] = rate_summary(first, seconds, env_steps, "env_steps")
    result["memory"] = {
        "rss_growth_bytes": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before_kib) * 1024,
        "rss_growth_compile_bytes": (rss_compile_kib - rss_before_kib) * 1024,
        "steady_rss_growth_bytes": (proc_status_kib("VmHWM") - rss_steady_before_kib) * 1024 if steady_vmhwm else None,
        "device_peak_bytes": device_peak_bytes(),
    }
    if "host" in figures:
        host_chunk, host_rollout, advantages = make_host_loop(parts, config)
        first, seconds, runner = time_calls(host_chunk, runner, args.reps)
        result["host"] = rate_summary(first, seconds, env_steps, "env_steps")
        device_rollout = jax.jit(lambda r: jax.lax.scan(parts.env_step, r, None, length=config.rollout_steps))
        for name, rollout in (("device_rollout", device_rollout), ("host_rollout", host_rollout)):
            # updates_per_chunk rollouts per timed call: the env steps of a chunk, without its optimization
            first, seconds, runner = time_calls(repeat(rollout, config.updates_per_chunk), runner, args.reps)
            result[name] = rate_summary(first, seconds, env_steps, "env_steps")
        if "fused" in figures:
            result["fused_update"] = bench_fused(parts, config, runner, device_rollout, advantages, args)
    return result


def bench_algorithm(algo: str, num_envs: int, args: argparse.Namespace) -> dict:
    """Figure 5 for one algorithm in this (fresh) process: env-steps/s and gradient-steps/s of update_chunk."""
    config = train_config("hppo" if algo in baselines.OFF_POLICY_ALGORITHMS else algo, num_envs, args)
    env, env_params = maze.make(args.difficulty)
    if algo in baselines.OFF_POLICY_ALGORITHMS:
        # learn from the first update; HyAR's VAE warm-up (8 steps here) passes inside the warm-up call
        off = baselines.offpolicy_config_for(algo, learning_starts=0, vae_pretrain_steps=8)
        algorithm = baselines.make_algorithm(algo, config, off, env)
        init, update_chunk = offpolicy.make_train(algorithm, config, off, env, env_params, total_steps=10**7)
        gradient_steps = off.gradient_steps * config.updates_per_chunk
        settings = dataclasses.asdict(off)
    else:
        init, update_chunk = ppo.make_train(config, env, env_params)
        gradient_steps = config.num_epochs * config.num_minibatches * config.updates_per_chunk
        settings = {}
    state = jax.jit(init)(jax.random.key(0))
    first, seconds, _ = time_calls(jax.jit(update_chunk), state, args.reps)
    env_steps = config.num_envs * config.rollout_steps * config.updates_per_chunk
    return {
        "algo": algo,
        "config": dataclasses.asdict(config),
        "offpolicy": settings,
        "env_steps": rate_summary(first, seconds, env_steps, "env_steps"),
        "gradient_steps": rate_summary(first, seconds, gradient_steps, "gradient_steps"),
        "gradient_steps_per_update": gradient_steps // config.updates_per_chunk,
    }


def make_optimizer_step(loss_fn, optimizer: optax.GradientTransformation):
    """jit((params, opt_state, batch, key) -> (params, opt_state, loss)): grad, optimizer.update, apply_updates."""

    def step(params, opt_state, batch: dict, key: jax.Array):
        grads, (metrics, _) = jax.grad(loss_fn, has_aux=True)(params, batch, jnp.float32(1.0), key)  # stage 2
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics["loss_total"]

    return jax.jit(step)


def bench_fused(parts: ppo.TrainerParts, config: TrainConfig, runner, rollout, advantages, args) -> dict:
    """Figure 2: one fused TART step against its three single-term steps, on one minibatch of a real rollout.

    rollout: jitted runner -> (runner, Transition (T, B, ...)); advantages: jit(parts.advantages).
    """
    key, column_key = jax.random.split(jax.random.key(1))
    runner, trajectory = rollout(runner)
    data = advantages(runner.carry, trajectory)
    # the trainer's minibatch: envs_per_minibatch whole env columns, every array has the env axis at 1
    columns = jax.random.permutation(column_key, config.num_envs)[: config.envs_per_minibatch]
    batch = jax.tree.map(lambda x: x[:, columns], data)
    fused = make_optimizer_step(parts.loss_fn, parts.optimizer)
    separate = [
        make_optimizer_step(objective.make_loss_fn(config, parts.agent, (term,)), parts.optimizer)
        for term in ("rl", "nce", "vq")
    ]

    def run(steps):
        def call(state):
            params, opt_state = state
            for _ in range(args.fused_steps):
                for step in steps:
                    params, opt_state, loss = step(params, opt_state, batch, key)
            return (params, opt_state), loss

        return call

    result = {"config": dataclasses.asdict(config), "minibatch_rows": config.rollout_steps * config.envs_per_minibatch}
    for name, steps in (("fused", [fused]), ("separate", separate)):
        first, seconds, _ = time_calls(run(steps), (runner.params, runner.learner.opt_state), args.reps)
        result[name] = rate_summary(first, seconds, args.fused_steps, "updates")
        result[name]["ms_per_update"] = 1e3 / result[name]["updates_per_s"]
    result["speedup"] = result["fused"]["updates_per_s"] / result["separate"]["updates_per_s"]
    return result


def forward(args: argparse.Namespace) -> list[str]:
    """The flags a child process needs to measure what this run measures."""
    return [f"--{name.replace('_', '-')}={getattr(args, name)}" for name in FORWARDED]


def child(algo: str, num_envs: int, figures: str, args: argparse.Namespace) -> dict:
    """bench_child in a fresh process (same flags), so memory peaks and compile caches are its own."""
    result = run_json([sys.executable, __file__, *forward(args), "--child", algo, str(num_envs), figures])
    line = f"{algo} {num_envs} envs: {result['device']['env_steps_per_s']:.3g} env-steps/s on device"
    print(line + (f", {result['host']['env_steps_per_s']:.3g} host loop" if "host" in result else ""), flush=True)
    return result


def main() -> None:
    """Children per (size, algo) for figures 1, 3, 4, then figure 2 here, then the report and the JSON."""
    args = parse_args()
    if args.child:
        algo, num_envs, figures = args.child
        bench = bench_algorithm if figures == "algorithm" else functools.partial(bench_child, figures=figures)
        print(json.dumps(bench(algo, int(num_envs), args=args)))
        return
    machine = machine_info()
    if args.algorithms_only:
        algorithms = {
            algo: run_json(
                [sys.executable, __file__, *forward(args), "--child", algo, str(args.algorithm_envs), "algorithm"]
            )
            for algo in args.algorithms
        }
        print_algorithms(algorithms, args.algorithm_envs)
        settings = {k: v for k, v in vars(args).items() if k not in ("out", "child")}
        out = pathlib.Path(args.out)
        out = out.with_name(out.stem + "_algorithms.json")
        write_json(out, {"machine": machine, "settings": settings, "results": {"algorithms": algorithms}})
        print(f"wrote {out}")
        return
    if "force_host_platform_device_count" in machine["xla_flags"]:
        print("warning: XLA_FLAGS forces host devices; the figures are meant for one device", file=sys.stderr)
    start = time.perf_counter()
    train, loops = {}, {}
    for num_envs in sorted(set(args.train_envs) | set(args.loop_envs)):
        algos = ("tart", "hppo") if num_envs in args.train_envs else ("tart",)
        figures = "device+host" if num_envs in args.loop_envs else "device"
        figures += "+fused" if num_envs == min(args.loop_envs) else ""  # in a process that has the rollout jitted
        results = {algo: child(algo, num_envs, figures if algo == "tart" else "device", args) for algo in algos}
        if num_envs in args.train_envs:
            train[num_envs] = results
        if num_envs in args.loop_envs:
            loops[num_envs] = results["tart"]
    fused = loops[min(args.loop_envs)].pop("fused_update")
    algorithms = {
        algo: run_json(
            [sys.executable, __file__, *forward(args), "--child", algo, str(args.algorithm_envs), "algorithm"]
        )
        for algo in args.algorithms
    }
    summary = summarize(train, loops, fused)
    print_report(machine, train, loops, fused, summary)
    print_algorithms(algorithms, args.algorithm_envs)
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "child")}
    results = {"train": train, "host_loop": loops, "fused_update": fused, "algorithms": algorithms, "summary": summary}
    write_json(pathlib.Path(args.out), {"machine": machine, "settings": settings, "results": results})
    print(f"wall time {time.perf_counter() - start:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
