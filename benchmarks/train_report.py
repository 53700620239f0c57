"""The tables and verdicts train_throughput.py prints: figures 1-5 and each ratio against its target."""

from __future__ import annotations

TARGETS = {"tart_over_hppo": 0.7, "fused_over_separate": 1.5, "device_over_host": 1.0, "device_over_host_16": 3.0}


def print_algorithms(algorithms: dict, num_envs: int) -> None:
    """Figure 5's table."""
    print(f"\n5. every algorithm at {num_envs} envs: env-steps/s and gradient-steps/s of update_chunk, median")
    # the peer of this figure is H-PPO, measured in the same run (its own fresh process)
    peer = algorithms.get("hppo", {}).get("env_steps", {}).get("env_steps_per_s")
    print(
        f"{'algo':>7} {'env-steps/s':>12} {'vs H-PPO':>9} {'gradient-steps/s':>17} {'grad steps / update':>20} "
        f"{'compile s':>9}"
    )
    for algo, r in algorithms.items():
        env_rate, grad_rate = r["env_steps"]["env_steps_per_s"], r["gradient_steps"]["gradient_steps_per_s"]
        ratio = f"{env_rate / peer:.2f}x" if peer else "-"
        print(
            f"{algo:>7} {env_rate:>12.3g} {ratio:>9} {grad_rate:>17.3g} {r['gradient_steps_per_update']:>20} "
            f"{r['env_steps']['compile_s']:>9.1f}"
        )


def verdict(value: float, target: float) -> str:
    return f"{value:.2f}x (target >= {target}x: {'PASS' if value >= target else 'FAIL'})"


def summarize(train: dict, loops: dict, fused: dict) -> dict:
    """The ratios of the three comparisons, with their PASS / FAIL against TARGETS."""
    rate = lambda r, part="device": r[part]["env_steps_per_s"]  # noqa: E731
    summary = {"tart_over_hppo": {n: rate(t["tart"]) / rate(t["hppo"]) for n, t in train.items()}}
    summary["device_over_host"] = {n: rate(r) / rate(r, "host") for n, r in loops.items()}
    rollout = {n: rate(r, "device_rollout") / rate(r, "host_rollout") for n, r in loops.items()}
    summary["device_over_host_rollout"] = rollout
    summary["fused_over_separate"] = fused["speedup"]
    summary["verdicts"] = {
        "tart_over_hppo": {n: verdict(x, TARGETS["tart_over_hppo"]) for n, x in summary["tart_over_hppo"].items()},
        "fused_over_separate": verdict(fused["speedup"], TARGETS["fused_over_separate"]),
        "device_over_host": {
            n: verdict(x, TARGETS["device_over_host_16" if n <= 16 else "device_over_host"])
            for n, x in summary["device_over_host"].items()
        },
    }
    return summary


def print_report(machine: dict, train: dict, loops: dict, fused: dict, summary: dict) -> None:
    """Tables of figures 1-4 and the verdicts."""
    print(f"\nmachine: nproc={machine['nproc']}, cpu={machine['cpu_model']}, jax {machine['jax_version']}, ", end="")
    print(f"devices={machine['jax_devices']}, XLA_FLAGS={machine['xla_flags']!r}")
    cell = lambda r: f"{r['env_steps_per_s']:.3g} ({r['env_steps_per_s_min']:.3g}-{r['env_steps_per_s_max']:.3g})"  # noqa: E731
    mib = lambda b: "-" if b is None else f"{b / 2**20:.0f}"  # noqa: E731
    print("\n1. training env-steps/s, median (min-max); 4. compile s, peak RSS growth MiB (compile+run / steady)")
    print(f"{'envs':>6} {'minibatches':>11} {'algo':>5} {'env-steps/s':>26} ", end="")
    print(f"{'compile s':>9} {'RSS MiB':>11} {'dev MiB':>7}")
    for n, pair in train.items():
        for algo, r in pair.items():
            memory = r["memory"]
            rss = f"{mib(memory['rss_growth_bytes'])} / {mib(memory['steady_rss_growth_bytes'])}"
            print(f"{n:>6} {r['config']['num_minibatches']:>11} {algo:>5} {cell(r['device']):>26} ", end="")
            print(f"{r['device']['compile_s']:>9.1f} {rss:>11} {mib(memory['device_peak_bytes']):>7}")
        print(f"{'':>6} TART / H-PPO: {summary['verdicts']['tart_over_hppo'][n]}")
    print(f"\n2. one minibatch of {fused['minibatch_rows']} rows (T x env columns), ms per combined update")
    for name in ("fused", "separate"):
        r = fused[name]
        print(f"{name:>9}: {r['ms_per_update']:.2f} ms ({r['updates_per_s']:.3g} updates/s), ", end="")
        print(f"compile {r['compile_s']:.1f} s")
    print(f"fused / separate: {summary['verdicts']['fused_over_separate']}")
    print("\n3. TART env-steps/s: on-device update_chunk against one jitted call per env step (host loop)")
    print(f"{'envs':>6} {'on device':>26} {'host loop':>26} {'ratio':>30} {'rollout only: ratio':>20}")
    for n, r in loops.items():
        ratio = summary["verdicts"]["device_over_host"][n]
        print(f"{n:>6} {cell(r['device']):>26} {cell(r['host']):>26} {ratio:>30} ", end="")
        print(f"{summary['device_over_host_rollout'][n]:>19.2f}x")
