"""Air-combat env throughput: agent steps/s of the env, an in-process batch and the worker pool, against
the raw JSBSim bound (2 FDMs x 6 substeps of bare `fdm.run()`) measured in the same run.

    python benchmarks/aircombat_throughput.py [--scenario medium] [--seconds 3] [--reps 3]
        [--out benchmarks/results/aircombat_throughput.json]

Every figure is the median of `--reps` timed windows of `--seconds` each (min-max printed too); episodes
reset inside the timed loop. Actions are drawn once from a fixed seed: a_d uniform over the 4 options (the
env masks the invalid ones), a_c uniform in [0.35, 0.65]^4 (near-neutral stick, so episodes last). No JAX
is imported: the figures are the simulator's alone.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))

from sims.aircombat.aircraft import Aircraft, InitialState  # noqa: E402
from sims.aircombat.env import AirCombatEnv  # noqa: E402
from sims.aircombat.pools import make_pool  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="medium", help="easy | medium | hard (batch and pool runs)")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of one timed window")
    parser.add_argument("--reps", type=int, default=3, help="timed windows per figure (the median is reported)")
    parser.add_argument("--batch", type=int, default=8, help="envs per in-process batch and per pool")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--out", default=str(ROOT / "results" / "aircombat_throughput.json"))
    return parser.parse_args()


def timed(step_once, steps_per_call: int, seconds: float, reps: int) -> dict:
    """Median / min / max of steps/s over `reps` windows of at least `seconds` each."""
    step_once()  # warm-up
    rates = []
    for _ in range(reps):
        calls, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            for _ in range(20):
                step_once()
            calls += 20
        rates.append(calls * steps_per_call / elapsed)
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates)}


def actions(count: int, num_envs: int = 1, seed: int = 0, options: bool = True):
    """a_d uniform over the options (or all NoOp) and near-neutral a_c, drawn once."""
    rng = np.random.default_rng(seed)
    a_d = rng.integers(0, 4, (count, num_envs)) if options else np.zeros((count, num_envs), np.int64)
    return a_d, rng.uniform(0.35, 0.65, (count, num_envs, 4)).astype(np.float32)


def bench_raw(seconds, reps):
    """The bound: two FDMs, 6 bare fdm.run() each per agent step (no control writes, no reads)."""
    jets = [Aircraft(), Aircraft()]
    for k, jet in enumerate(jets):
        jet.reset(InitialState(0.0, 3000.0 * k, 6000.0, 0.0, 250.0))
    runs = [jet.fdm.run for jet in jets]
    counter = [0]

    def step():
        for run in runs:
            for _ in range(6):
                run()
        counter[0] += 1
        if counter[0] % 1800 == 0:  # keep the jets airborne: a fresh episode every 3 simulated minutes
            for k, jet in enumerate(jets):
                jet.reset(InitialState(0.0, 3000.0 * k, 6000.0, 0.0, 250.0))

    return timed(step, 1, seconds, reps)


def bench_env(scenario, seconds, reps, options=True):
    env = AirCombatEnv(scenario)
    env.reset(seed=0)
    a_d, a_c = actions(4096, options=options)
    k = [0]

    def step():
        i = k[0] % 4096
        k[0] += 1
        _, _, terminated, truncated, _ = env.step((int(a_d[i, 0]), a_c[i, 0]))
        if terminated or truncated:
            env.reset()

    return timed(step, 1, seconds, reps)


def bench_pool(scenario, num_envs, num_workers, seconds, reps):
    a_d, a_c = actions(512, num_envs)
    with make_pool(scenario, num_envs, num_workers=num_workers, seed=0) as pool:
        pool.reset()
        k = [0]

        def step():
            i = k[0] % 512
            k[0] += 1
            pool.step(a_d[i], a_c[i])

        return timed(step, num_envs, seconds, reps)


def fmt(figure: dict) -> str:
    return f"{figure['median']:8.0f} ({figure['min']:.0f}-{figure['max']:.0f})"


def main():
    args = parse_args()
    cores = len(os.sched_getaffinity(0))
    results = {"raw_jsbsim": bench_raw(args.seconds, args.reps)}
    raw = results["raw_jsbsim"]["median"]
    print(f"machine: {cores} cores, {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    print(f"raw JSBSim bound (2 FDMs x 6 fdm.run()):      {fmt(results['raw_jsbsim'])} agent steps/s")
    for scenario in ("easy", "medium", "hard"):
        for options in (False, True):
            name = f"env_{scenario}" + ("_random_options" if options else "_noop")
            figure = results[name] = bench_env(scenario, args.seconds, args.reps, options)
            overhead = figure["overhead_over_raw"] = raw / figure["median"] - 1
            label = "random a_d" if options else "NoOp a_d  "
            print(f"1 env, {scenario:<6}, {label}:             {fmt(figure)}   env overhead over raw {overhead:+.0%}")
    figure = results["batch_in_process"] = bench_pool(args.scenario, args.batch, 0, args.seconds, args.reps)
    print(f"in-process batch of {args.batch} ({args.scenario}):           {fmt(figure)}")
    single = None
    for workers in args.workers:
        figure = results[f"pool_{workers}_workers"] = bench_pool(
            args.scenario, args.batch, workers, args.seconds, args.reps
        )
        single = single or figure["median"]
        usable = min(workers, cores)
        efficiency = figure["median"] / (single * usable)
        figure["scaling_efficiency"] = efficiency
        ratio = figure["median"] / results["batch_in_process"]["median"]
        print(
            f"pool, {workers} worker(s) x {args.batch // workers} envs ({args.scenario}):     {fmt(figure)}   "
            f"vs in-process {ratio:.2f}x, efficiency over {usable} core(s) {efficiency:.0%}"
        )
    env_overhead = results["env_easy_noop"]["overhead_over_raw"]
    print(
        f"target: env overhead <= 30% over raw JSBSim in-process (Easy, NoOp: no missiles): {env_overhead:+.0%} ->",
        "PASS" if env_overhead <= 0.30 else "FAIL",
    )
    if cores >= 2:
        efficiency = results["pool_2_workers"]["scaling_efficiency"] if "pool_2_workers" in results else float("nan")
        verdict = "PASS" if efficiency >= 0.8 else "FAIL"
        print(
            f"target: pool scaling efficiency >= 80% per added core (2 workers, {cores} cores): {efficiency:.0%} ->",
            verdict,
        )
    best = max(("batch_in_process", *[f"pool_{w}_workers" for w in args.workers]), key=lambda k: results[k]["median"])
    print(f"fastest batched configuration here: {best}")
    record = {
        "machine": {"cores": cores, "python": platform.python_version(), "processor": platform.processor()},
        "settings": vars(args),
        "results": results,
    }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
