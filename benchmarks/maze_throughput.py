"""Throughput and memory of the pure-JAX maze against POGEMA 1.4.0 on the same maps.

    python benchmarks/maze_throughput.py [--quick] [--difficulties easy medium hard]
        [--num-envs 1 256 4096 16384] [--pogema-python pogema_venv/bin/python]
        [--out benchmarks/results/maze_throughput.json]

JAX: one jitted `lax.scan` of S vmapped `env.step`s (auto-reset included) under uniform random hybrid
actions sampled inside the scan; the scan folds the observations and rewards into a checksum so XLA
cannot drop the observation. POGEMA: `benchmarks/pogema_peer.py` in the pogema venv (numpy<2), the full
`pogema_v0` stack with one agent (Easy, Medium) or 1 random + 8 `BatchAStarAgent` agents (Hard).
"""

from __future__ import annotations

import os

# XLA:CPU's concurrency-optimized scheduler can deadlock on this machine, so it is off by default;
# an XLA_FLAGS the user set wins (it must be in place before jax is imported).
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

import argparse
import contextlib
import ctypes
import gc
import json
import pathlib
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import machine_info, proc_status_kib, reset_peak_rss, run_json, write_json

from envs_jax import maze
from envs_jax.maze import layouts

ROOT = pathlib.Path(__file__).resolve().parent
TARGET_ENVS = 4096
TARGET_RATIO = {"easy": 30.0, "medium": 30.0, "hard": 100.0}  # the speed-up targets at 4096 envs
MIN_CALL_S = 0.5  # least wall time of one timed call
# Rough env-steps/s on a 2-core CPU at (1, 256, >= 4096) envs, only to pick S; a call that still runs
# short is recompiled longer.
GUESS_RATE = {"easy": (8e4, 1.3e6, 2.0e6), "medium": (6e4, 9e5, 1.3e6), "hard": (1e4, 1e5, 2e5)}


def _default_pogema_python() -> str:
    """The first of <repo>/pogema_venv and ../pogema_venv (next to the checkout) that exists."""
    for venv in (ROOT.parent / "pogema_venv", ROOT.parent.parent / "pogema_venv"):
        if (venv / "bin" / "python").exists():
            return str(venv / "bin" / "python")
    return str(ROOT.parent / "pogema_venv" / "bin" / "python")


def parse_args() -> argparse.Namespace:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4096 envs only, fewer repetitions")
    parser.add_argument("--difficulties", nargs="+", default=["easy", "medium", "hard"], choices=list(TARGET_RATIO))
    parser.add_argument("--num-envs", nargs="+", type=int, default=[1, 256, 4096, 16384])
    # pogema 1.4.0 pins numpy < 2, so it lives in a venv of its own (benchmarks/README.md says how)
    parser.add_argument("--pogema-python", default=os.environ.get("POGEMA_PYTHON", _default_pogema_python()))
    parser.add_argument("--out", default=str(ROOT / "results" / "maze_throughput.json"))
    parser.add_argument("--rss-child", nargs=3, metavar=("DIFFICULTY", "NUM_ENVS", "REPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.quick:
        args.num_envs = [TARGET_ENVS]
    args.reps = 3 if args.quick else 5
    args.pogema_seconds = 0.5 if args.quick else 1.0
    return args


def tree_nbytes(tree) -> int:
    """Sum of the array leaves' nbytes (Python scalars such as params.horizon are left out)."""
    return int(sum(leaf.nbytes for leaf in jax.tree.leaves(tree) if hasattr(leaf, "nbytes")))


def release_free_memory() -> None:
    """Hand the heap's free pages back to the OS (glibc malloc_trim; a no-op where it is missing)."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def make_rollout(env, num_envs: int):
    """(state, key, params, num_steps) -> (state, checksum): S vmapped random-action steps in one scan."""
    step = jax.vmap(env.step, (0, 0, 0, None))

    def run(state, key, params, num_steps):
        def body(carry, _):
            state, key, checksum = carry
            key, k_option, k_heading, k_step = jax.random.split(key, 4)
            action = (
                jax.random.randint(k_option, (num_envs,), 0, 3),
                jax.random.uniform(k_heading, (num_envs, 2), minval=-1.0, maxval=1.0),
            )
            obs, state, reward, *_ = step(jax.random.split(k_step, num_envs), state, action, params)
            # Consuming every observation field keeps XLA from dead-code-eliminating the observation.
            used = obs["local"].sum() + obs["vector"].sum() + obs["action_mask"].sum() + reward.sum()
            return (state, key, checksum + used), None

        (state, _, checksum), _ = jax.lax.scan(body, (state, key, jnp.float32(0.0)), length=num_steps)
        return state, checksum

    return jax.jit(run, static_argnums=3, donate_argnums=0)


def compile_rollout(env, params, num_envs: int, num_steps: int):
    """AOT-compiled (batched reset, rollout) and the wall seconds the two compilations took."""
    start = time.perf_counter()
    keys = jax.random.split(jax.random.key(0), num_envs)
    batched_reset = jax.vmap(env.reset, (0, None))
    reset = jax.jit(batched_reset).lower(keys, params).compile()
    state_shape = jax.eval_shape(batched_reset, keys, params)[1]
    rollout = make_rollout(env, num_envs).lower(state_shape, jax.random.key(0), params, num_steps).compile()
    return reset, rollout, time.perf_counter() - start


def time_calls(rollout, state, params, reps: int) -> tuple[list[float], object]:
    """Wall seconds of `reps` timed calls after one warm-up call; returns the final state too."""
    key = jax.random.key(1)
    state, checksum = rollout(state, key, params)
    checksum.block_until_ready()
    seconds = []
    for rep in range(reps):
        start = time.perf_counter()
        state, checksum = rollout(state, jax.random.fold_in(key, rep), params)
        jax.block_until_ready((state, checksum))
        seconds.append(time.perf_counter() - start)
    assert np.isfinite(float(checksum)), "non-finite observation checksum"
    return seconds, state


def bench_jax(difficulty: str, num_envs: int, reps: int, measure_rss: bool = False) -> dict:
    """Env-steps/s of one (difficulty, num_envs); with measure_rss the peak RSS growth of the run.

    S comes from GUESS_RATE; when the calls still run short, S is scaled up and the whole measurement
    (compile, RSS baseline, reset, timing) is redone once.
    """
    env, params = maze.make(difficulty)
    guess = GUESS_RATE[difficulty][(num_envs >= 256) + (num_envs >= 4096)]
    num_steps = max(8, int(MIN_CALL_S * 1.4 * guess / num_envs))
    for attempt in range(2):
        reset, rollout, compile_s = compile_rollout(env, params, num_envs, num_steps)
        # RSS baseline after compiling, so the growth is the batch's runtime memory, not the compiler's
        release_free_memory()  # else memory freed by earlier runs is reused without showing as growth
        rss_before, peak_reset = proc_status_kib("VmRSS"), measure_rss and reset_peak_rss()
        _, state = reset(jax.random.split(jax.random.key(2), num_envs), params)
        seconds, state = time_calls(rollout, state, params, reps)
        rss_peak = proc_status_kib("VmHWM")
        del state
        if attempt or min(seconds) >= 0.9 * MIN_CALL_S:
            break
        num_steps = int(num_steps * 1.3 * MIN_CALL_S / min(seconds)) + 1
    rates = [num_envs * num_steps / s for s in seconds]
    result = {"num_envs": num_envs, "scan_steps": num_steps, "compile_s": compile_s, "call_s": seconds}
    result.update(steps_per_s=statistics.median(rates), steps_per_s_min=min(rates), steps_per_s_max=max(rates))
    if measure_rss:
        result["rss_growth_bytes"] = (rss_peak - rss_before) * 1024
        result["rss_growth_bytes_per_env"] = result["rss_growth_bytes"] / num_envs
        note = "VmHWM reset via /proc/self/clear_refs" if peak_reset else "no clear_refs: an earlier peak hides growth"
        result["rss_method"] = f"VmHWM after - VmRSS before (/proc/self/status), {note}"
    return result


def episode_memory(difficulty: str) -> dict:
    """Bytes of one un-batched EnvState and observation, and of the shared params (layout tables)."""
    env, params = maze.make(difficulty)
    obs, state = env.reset(jax.random.key(0), params)
    return {"state_bytes": tree_nbytes(state), "obs_bytes": tree_nbytes(obs), "params_bytes": tree_nbytes(params)}


def dump_layouts(difficulty: str, path: pathlib.Path) -> None:
    """The JAX env's train layouts and agent-0 (start, goal) pairs as an .npz for the POGEMA peer."""
    walls = layouts.layout_splits(difficulty)["train"]
    free = ~walls.reshape(len(walls), -1)
    distance = np.stack([layouts.distance_table(w) for w in walls])  # [layout, goal, start], symmetric
    # the rule of tables.build_params: free cells at shortest-path distance >= the difficulty's minimum
    pairs = (distance >= layouts.DIFFICULTIES[difficulty].min_start_goal_distance) & (distance < layouts.UNREACHABLE)
    np.savez(path, walls=walls, pairs=pairs & free[:, :, None] & free[:, None, :])


def bench_jax_fresh(difficulty: str, num_envs: int, reps: int) -> dict:
    """`bench_jax` with RSS growth, in a fresh process: in this one, memory that earlier runs freed is
    reused without showing as growth (Hard at 4096 envs: 9.0 KB/env fresh, 1.4 KB/env after Medium)."""
    return run_json([sys.executable, __file__, "--rss-child", difficulty, str(num_envs), str(reps)])


def bench_pogema(difficulty: str, args, tmp: pathlib.Path) -> dict:
    """Run the peer in the pogema venv on the same layouts; its JSON summary."""
    if not pathlib.Path(args.pogema_python).exists():
        raise SystemExit(
            f"no POGEMA python at {args.pogema_python}: create it with `python -m venv pogema_venv && "
            "pogema_venv/bin/pip install pogema==1.4.0`, or pass --pogema-python / set POGEMA_PYTHON"
        )
    path = tmp / f"{difficulty}.npz"
    dump_layouts(difficulty, path)
    background = layouts.DIFFICULTIES[difficulty].num_background_agents
    command = [args.pogema_python, str(ROOT / "pogema_peer.py"), "--layouts", str(path), "--background"]
    return run_json(command + [str(background), "--reps", str(args.reps), "--min-seconds", str(args.pogema_seconds)])


def print_report(results: dict, machine: dict) -> None:
    """The table of JAX vs POGEMA steps/s and the PASS/FAIL line of the issue's 4096-env targets."""
    print(f"machine: nproc={machine['nproc']}, cpu={machine['cpu_model']}, jax {machine['jax_version']},", end=" ")
    print(f"devices={machine['jax_devices']}, XLA_FLAGS={machine['xla_flags']!r}")
    print(f"{'difficulty':<10} {'envs':>6} {'JAX steps/s (min-max)':>32} {'x 1 env':>8} ", end="")
    print(f"{'POGEMA steps/s (min-max)':>26} {'JAX/POGEMA':>11}")
    verdicts = []
    for difficulty, entry in results.items():
        pogema, runs = entry["pogema"], entry["jax"]
        one_env = next((r["steps_per_s"] for r in runs if r["num_envs"] == 1), None)
        for r in runs:
            scale = f"{r['steps_per_s'] / one_env:8.1f}" if one_env else f"{'-':>8}"
            jax_cell = f"{r['steps_per_s']:.3g} ({r['steps_per_s_min']:.3g}-{r['steps_per_s_max']:.3g})"
            pog_cell = f"{pogema['steps_per_s']:.3g} ({pogema['steps_per_s_min']:.3g}-{pogema['steps_per_s_max']:.3g})"
            print(f"{difficulty:<10} {r['num_envs']:>6} {jax_cell:>32} {scale} {pog_cell:>26} {r['ratio']:>10.1f}x")
        verdicts.append(f"{difficulty} {entry['target']['verdict']}")
        mem = entry["memory"]
        sizes = f"state {mem['state_bytes']} B, obs {mem['obs_bytes']} B, params {mem['params_bytes']} B"
        print(f"{'':<10} memory per episode: {sizes}")
        rss = next((r for r in runs if "rss_growth_bytes_per_env" in r), None)
        if rss:
            print(f"{'':<10} peak RSS growth at {rss['num_envs']} envs: {rss['rss_growth_bytes_per_env']:.0f} B/env")
    print(
        "targets: at 4096 envs: at least 30x POGEMA's full env stack on Easy and Medium, and at least 100x POGEMA"
        " with A* background agents on Hard: " + ", ".join(verdicts)
    )


def verdict(difficulty: str, runs: list[dict]) -> dict:
    """PASS / FAIL of the 4096-env target of one difficulty (n/a when 4096 envs were not run)."""
    ratio = next((r["ratio"] for r in runs if r["num_envs"] == TARGET_ENVS), None)
    passed = "n/a" if ratio is None else "PASS" if ratio >= TARGET_RATIO[difficulty] else "FAIL"
    return {"required": TARGET_RATIO[difficulty], "ratio": ratio, "verdict": passed}


def main() -> None:
    """JAX sizes then the POGEMA peer, per difficulty (both under the same machine load), then the report."""
    args = parse_args()
    if args.rss_child:
        difficulty, num_envs, reps = args.rss_child
        print(json.dumps(bench_jax(difficulty, int(num_envs), int(reps), measure_rss=True)))
        return
    machine = machine_info()
    results = {}
    largest = max(args.num_envs)
    with tempfile.TemporaryDirectory() as tmp:
        for difficulty in args.difficulties:
            runs = []
            for num_envs in sorted(args.num_envs):
                bench = bench_jax_fresh if num_envs == largest else bench_jax
                runs.append(bench(difficulty, num_envs, args.reps))
                print(f"{difficulty} {num_envs} envs: {runs[-1]['steps_per_s']:.3g} steps/s", flush=True)
            pogema = bench_pogema(difficulty, args, pathlib.Path(tmp))
            print(f"{difficulty} POGEMA: {pogema['steps_per_s']:.3g} steps/s", flush=True)
            for r in runs:
                r["ratio"] = r["steps_per_s"] / pogema["steps_per_s"]
            results[difficulty] = {"jax": runs, "pogema": pogema, "memory": episode_memory(difficulty)}
            results[difficulty]["target"] = verdict(difficulty, runs)
    print_report(results, machine)
    config = {k: v for k, v in vars(args).items() if k != "out"}
    write_json(pathlib.Path(args.out), {"machine": machine, "config": config, "results": results})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
