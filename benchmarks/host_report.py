"""The tables host_throughput.py prints: its figures 1-4 for the terminal and a markdown snippet for
benchmarks/README.md."""

from __future__ import annotations

import argparse
import shlex
import sys

PHASES = ("env", "policy", "learn")  # the parts of one host-driver update, timed apart (figure 3)


def cell(figure: dict) -> str:
    return f"{figure['median']:.0f} ({figure['min']:.0f}-{figure['max']:.0f})"


def print_report(machine: dict, args: argparse.Namespace, results: dict) -> None:
    """The tables of figures 1-4."""
    print(
        f"\nmachine: nproc={machine['nproc']}, cpu={machine['cpu_model']}, jax {machine['jax_version']}, "
        f"jsbsim {machine['jsbsim_version']}, devices={machine['jax_devices']}, load average "
        f"{machine['load_average_start']} -> {machine['load_average_end']}"
    )
    print(
        f"pool: {args.num_envs} {args.scenario} envs, {args.workers} workers; T = {args.rollout_steps} "
        f"({args.num_envs * args.rollout_steps} env steps per update); median (min-max) of {args.reps} rounds "
        "after 1 warm-up round"
    )
    print("\n1-2. env-steps/s: the bare pool (random actions; the driver's own actions replayed), driver 2's update")
    print(
        f"{'algo':>6} {'pool alone':>20} {'pool, driver actions':>21} {'driver 2 update':>20} {'driver / pool':>14} "
        f"{'env share':>10} {'compile s':>10}"
    )
    for algo, r in results.items():
        print(
            f"{algo:>6} {cell(r['pool_alone']):>20} {cell(r['pool_alone_policy_actions']):>21} "
            f"{cell(r['driver']):>20} {r['driver_over_pool_alone']:>13.2f}x "
            f"{r['driver_env_share']['median']:>10.0%} {r['compile_s']['driver']:>10.1f}"
        )
    for algo, r in results.items():
        ends = r["episode_ends_per_1000_env_steps"]
        print(
            f"{algo:>6} episode ends per 1000 env steps: pool alone {ends['pool_alone']:.1f}, replayed "
            f"{ends['pool_replay']:.1f}, driver 2 {ends['driver']:.1f}"
        )
    print("\n3. time per env step, us (share of the update), the rebuilt update timed by phase; pool alone for scale")
    print(
        f"{'algo':>6} {'env':>16} {'policy':>16} {'learn':>16} {'total':>8} {'env-steps/s':>12} {'pool alone us':>14}"
    )
    for algo, r in results.items():
        us, share = r["split_us_per_env_step"], r["split_shares"]
        cells = [f"{us[p]['median']:.0f} ({share[p]['median']:.0%})" for p in PHASES]
        print(
            f"{algo:>6} {cells[0]:>16} {cells[1]:>16} {cells[2]:>16} {us['total']['median']:>8.0f} "
            f"{r['split_update']['median']:>12.0f} {1e6 / r['pool_alone']['median']:>14.0f}"
        )
    half = args.num_envs // 2
    print(
        f"\n4. rollout env-steps/s (decide + step + record, no learn): one pool of {args.num_envs} envs x "
        f"{args.workers} workers, synchronous, against two pools of {half} envs x {args.half_workers} worker(s), "
        "one half stepped in a thread while the other decides"
    )
    print(f"{'algo':>6} {'synchronous':>20} {'overlapped halves':>20} {'overlap / sync':>15}")
    for algo, r in results.items():
        print(
            f"{algo:>6} {cell(r['rollout_sync']):>20} {cell(r['rollout_overlap']):>20} {r['overlap_over_sync']:>14.2f}x"
        )


def print_readme(machine: dict, args: argparse.Namespace, results: dict, wall_s: float) -> None:
    """A markdown snippet for benchmarks/README.md (the figures of this run)."""
    command = shlex.join(["python", "benchmarks/host_throughput.py", *sys.argv[1:]])
    half = args.num_envs // 2
    lines = [
        "## Host-driver throughput (benchmarks/host_throughput.py)",
        "",
        f"Machine: {machine['nproc']} cores ({machine['cpu_model']}), jax {machine['jax_version']}, jsbsim "
        f"{machine['jsbsim_version']}, load average {machine['load_average_start']} at the start. Command: "
        f"`{command}` ({wall_s:.0f} s wall). {args.num_envs} {args.scenario.capitalize()} envs, "
        f"{args.workers} workers, T = {args.rollout_steps}; median (min-max) of {args.reps} rounds after a warm-up.",
        "",
        "| algo | pool alone env-steps/s | pool, driver's actions | driver 2 env-steps/s | driver / pool | "
        "env / policy / learn us per env step | shares | overlap / sync rollout |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for algo, r in results.items():
        us, share = r["split_us_per_env_step"], r["split_shares"]
        lines.append(
            f"| `{algo}` | {cell(r['pool_alone'])} | {cell(r['pool_alone_policy_actions'])} | {cell(r['driver'])} | "
            f"**{r['driver_over_pool_alone']:.2f}x** | "
            + " / ".join(f"{us[p]['median']:.0f}" for p in PHASES)
            + " | "
            + " / ".join(f"{share[p]['median']:.0%}" for p in PHASES)
            + f" | **{r['overlap_over_sync']:.2f}x** |"
        )
    overlap = (
        f"Overlap: two pools of {half} envs x {args.half_workers} worker(s), one stepped in a thread while the "
        f"main thread decides for the other (half-batch policy), against one pool of {args.num_envs} envs x "
        f"{args.workers} workers and the full-batch policy; rollout only (decide + step + record), no learn."
    )
    lines += ["", overlap]
    print("\n--- markdown for benchmarks/README.md ---\n" + "\n".join(lines) + "\n---")
