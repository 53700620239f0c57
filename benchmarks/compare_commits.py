"""Driver 1 (the on-device trainer) at this checkout against another commit, measured in one run.

    python benchmarks/compare_commits.py --ref acaabcb [--rounds 2] [--out benchmarks/results/compare_commits.json]

For a refactor that must not cost speed: the same `benchmarks/train_throughput.py --child` measurements (TART
and H-PPO env-steps/s of jit(update_chunk) on the Easy maze; TART's fused Eq. (10) step against its three
single-term steps) run in fresh processes from a git worktree of `--ref` and from this checkout, alternating
(ref, head, ref, head, ...) so that a drift of the machine's speed hits both alike. Each tree imports its own
packages (PYTHONPATH = the tree; every child prints the file it imported tart_jax from). Reported: the median
over rounds of each figure and head / ref, with the min-max of the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

from common import machine_info, write_json

ROOT = pathlib.Path(__file__).resolve().parent
HEAD_TREE = ROOT.parent
# (algo, num_envs, figures of train_throughput's child): TART at two sizes (fused step at the first), H-PPO
CASES = (("tart", 256, "device+host+fused"), ("tart", 1024, "device"), ("hppo", 1024, "device"))


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ref", required=True, help="the commit to compare against (any git revision)")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (each runs every case per tree)")
    parser.add_argument("--reps", type=int, default=3, help="timed calls per child after its warm-up call")
    parser.add_argument("--quick", action="store_true", help="16 envs, T = 8: checks the script runs")
    parser.add_argument("--out", default=str(ROOT / "results" / "compare_commits.json"))
    return parser.parse_args()


def run_child(tree: pathlib.Path, algo: str, num_envs: int, figures: str, args: argparse.Namespace) -> dict:
    """One train_throughput child from `tree`, importing `tree`'s packages; its JSON result."""
    flags = ["--rollout-steps=8", "--chunk-env-steps=128", "--fused-steps=3"] if args.quick else []
    command = [
        sys.executable,
        str(tree / "benchmarks" / "train_throughput.py"),
        f"--reps={args.reps}",
        *flags,
        "--child",
        algo,
        str(num_envs),
        figures,
    ]
    env = dict(os.environ, PYTHONPATH=str(tree))
    done = subprocess.run(command, capture_output=True, text=True, cwd=tree, env=env)
    if done.returncode:
        raise RuntimeError(f"{' '.join(command)} in {tree} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def imported_from(tree: pathlib.Path) -> str:
    """The file tart_jax is imported from with PYTHONPATH = tree (a check that each tree runs its own code)."""
    code = "import tart_jax.ppo as p; print(p.__file__)"
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tree, env=env, check=True
    ).stdout.strip()


def figures_of(result: dict) -> dict[str, float]:
    """The figures compared: env-steps/s on device, and the fused / separate optimizer steps where measured."""
    figures = {"env_steps_per_s": result["device"]["env_steps_per_s"]}
    if "fused_update" in result:
        fused = result["fused_update"]
        figures["fused_updates_per_s"] = fused["fused"]["updates_per_s"]
        figures["separate_updates_per_s"] = fused["separate"]["updates_per_s"]
        figures["fused_over_separate"] = fused["speedup"]
    return figures


def main() -> None:
    args = parse_args()
    cases = (("tart", 16, "device+host+fused"), ("hppo", 16, "device")) if args.quick else CASES
    ref = subprocess.run(
        ["git", "rev-parse", args.ref], capture_output=True, text=True, check=True, cwd=HEAD_TREE
    ).stdout.strip()
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=HEAD_TREE
    ).stdout.strip()
    dirty = bool(
        subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, cwd=HEAD_TREE
        ).stdout.strip()
    )
    with tempfile.TemporaryDirectory(prefix="ref-tree-") as scratch:
        ref_tree = pathlib.Path(scratch) / "ref"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(ref_tree), ref], check=True, cwd=HEAD_TREE, capture_output=True
        )
        try:
            trees = {"ref": ref_tree, "head": HEAD_TREE}
            sources = {name: imported_from(tree) for name, tree in trees.items()}
            for name, source in sources.items():
                print(f"{name}: tart_jax from {source}", flush=True)
            runs: dict = {f"{a}/{n}": {"ref": [], "head": []} for a, n, _ in cases}
            for round_index in range(args.rounds):
                for name, tree in trees.items():
                    for algo, num_envs, figures in cases:
                        figures_now = figures_of(run_child(tree, algo, num_envs, figures, args))
                        runs[f"{algo}/{num_envs}"][name].append(figures_now)
                        print(
                            f"round {round_index + 1} {name:>4} {algo} {num_envs}: "
                            + ", ".join(f"{k} {v:.4g}" for k, v in figures_now.items()),
                            flush=True,
                        )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(ref_tree)], cwd=HEAD_TREE, capture_output=True)
    summary = {}
    print(
        f"\nhead {head[:7]}{' (uncommitted changes)' if dirty else ''} against ref {ref[:7]}, median of "
        f"{args.rounds} rounds (min-max)"
    )
    for case, by_tree in runs.items():
        summary[case] = {}
        for figure in by_tree["head"][0]:
            values = {name: [run[figure] for run in by_tree[name]] for name in ("ref", "head")}
            ratio = statistics.median(values["head"]) / statistics.median(values["ref"])
            summary[case][figure] = {
                **{f"{name}_median": statistics.median(v) for name, v in values.items()},
                "head_over_ref": ratio,
                "rounds": values,
            }
            cell = lambda v: f"{statistics.median(v):.4g} ({min(v):.4g}-{max(v):.4g})"  # noqa: E731
            print(
                f"{case:>10} {figure:>24}: ref {cell(values['ref'])}, head {cell(values['head'])}, "
                f"head / ref {ratio:.3f}"
            )
    result = {
        "machine": machine_info(),
        "ref": ref,
        "head": head,
        "head_dirty": dirty,
        "sources": sources,
        "args": vars(args),
        "summary": summary,
    }
    write_json(pathlib.Path(args.out), result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
