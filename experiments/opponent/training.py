"""Train Hard's learned opponent, freeze it into numpy weights, measure it, and (with --ship) ship it.

    python -m experiments.opponent                       # 3 generations into runs/opponent/
    python -m experiments.opponent --ship                # ... and install the last one as hard-learned's opponent
    python -m experiments.opponent --resume              # continue an interrupted training

The paper's Hard opponent is a learned pursuer "pre-trained and fixed during both training and evaluation"
(Sec. IV-B, after He et al. 2023); its weights are not public, so we train our own with this project's trainer.

**Recipe** (our choices, written into the manifest):
- The learner sits in **the opponent's seat of the Hard geometry**: Hard's start distribution with the seats
  swapped (`Geometry.swap_seats`) and the weapons swapped, so it starts where Hard's opponent starts, armed and
  defending as the ownship is (missiles, gun, countermeasures; the same masks and budgets).
- **H-PPO** (`--algo hppo` of experiments.aircombat: no representation, an MLP over the 40 features): the
  smallest actor of our PPO family to freeze into numpy (about 45k floats), and no history to carry.
- **Generation 1** trains against a uniform mix of the scripted pilots (`--scripted`, default the pursuer and the
  reactive pilot), one drawn per episode (`ScenarioConfig.opponent_mix`). **Generation g > 1** trains against a
  uniform mix of the scripted pilots and the frozen generations 1 .. g-1 (fictitious self-play, as LAG's
  self-play runner samples its opponents from the pool of earlier policies), warm-started from generation
  g-1's best params with a fresh optimizer. Each generation is one experiments.aircombat run (its validation
  picks the best checkpoint against its own mix) of `--steps-per-generation` env steps, without a curriculum.
- The frozen pilot plays its **sampled** policy with its own seeded generator (`learned_pilot`).

**Strength** (`strength.json`, the manifest's "strength", docs/experiments.md): every generation and the scripted
pursuer in the opponent's seat of the real Hard scenario, against ownships that do nothing, fly each scripted
pilot, or fly each generation, over the same `--test-episodes` test seeds (evaluation pool 1); win = the ownship
is lost (shot down or crashed) and the opponent flies on, loss = the ownship wins, draw = the rest. Replays
(ACMI + track PNG) of the last generation against the scripted pursuer's ownship go to replays/.

Outputs in `<out_dir>/<name>/`: gen<g>/ (each generation's experiments.aircombat run), gen<g>.npz + .json (the
frozen policies), strength.json, replays/. `--ship` copies the last generation to
sims/aircombat/learned_pursuer.npz + .json (the manifest: the command, configs, seeds, budget, commit, strength).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np
import tyro

from experiments import aircombat
from experiments.aircombat.config import AirCombatConfig, preset_config
from experiments.aircombat.session import load_run
from experiments.harness import chunk_loop, config_layers, reporting
from experiments.harness.config_layers import ConfigError
from experiments.harness.progress import NonFiniteError
from experiments.harness.reporting import wilson
from sims.aircombat import duels, learned_pilot, scenarios
from sims.aircombat.host_env import evaluation_seed
from sims.aircombat.observation import OBSERVATION
from sims.aircombat.opponents import PILOTS
from sims.aircombat.pool import PoolTimeoutError
from sims.aircombat.pool_worker import WorkerError
from sims.aircombat.replay import plot_tracks, write_acmi

SHIPPED = learned_pilot.PACKAGE_DIR / scenarios.LEARNED_PURSUER
OWNSHIPS = (duels.NOOP_PILOT, "evader", "reactive", "pursuer")  # the references that learn nothing
SCRIPTED_OPPONENT = "scripted pursuer"


@dataclasses.dataclass(frozen=True)
class OpponentConfig:
    """The learned opponent's training (module docstring: the recipe)."""

    generations: int = 3  # 1: against the scripted pilots only; each later one adds the earlier generations
    steps_per_generation: int = 600_000  # env steps of each generation's training
    scripted: tuple[str, ...] = ("pursuer", "reactive")  # the scripted pilots in every generation's mix
    num_envs: int = 16  # training envs (one seed)
    test_episodes: int = 32  # strength: episodes per pairing (the test seeds of evaluation pool 1)
    replays: int = 2  # replays of the last generation against the scripted pursuer ownship
    preset: Literal["default", "tiny"] = "default"  # experiments.aircombat's preset under each generation
    max_steps: int | None = None  # episode horizon (None: the preset's; the tiny preset's is 24)
    name: str = "opponent"
    out_dir: str = "runs"
    resume: bool = False  # continue: finished generations are kept, an interrupted one resumes its checkpoint
    ship: bool = False  # install the last generation as sims/aircombat/learned_pursuer.npz + .json
    force: bool = False  # with --ship: ship a run of another preset or horizon than the default's too
    num_workers: int | None = None  # pool and duel worker processes (None: one per core; 0: in-process)
    seed: int = 0


def check(config: OpponentConfig) -> OpponentConfig:
    config_layers.check_at_least(
        1,
        generations=config.generations,
        steps_per_generation=config.steps_per_generation,
        num_envs=config.num_envs,
        test_episodes=config.test_episodes,
        max_steps=config.max_steps,
    )
    config_layers.check_at_least(0, replays=config.replays, num_workers=config.num_workers)
    if config.ship and not config.force and (config.preset != "default" or config.max_steps is not None):
        raise ConfigError(
            f"--ship replaces the shipped opponent ({SHIPPED}) and is meant for the default preset's full-horizon "
            f"training, not --preset {config.preset}"
            + (f" --max-steps {config.max_steps}" if config.max_steps else "")
            + "; pass --force to ship it anyway"
        )
    unknown = [name for name in config.scripted if name not in PILOTS]
    if unknown or not config.scripted:
        raise ConfigError(f"scripted must name scripted pilots among {sorted(PILOTS)}, got {list(config.scripted)}")
    config_layers.check_name(config.name)
    return config


def seat_scenario(mix: tuple[str, ...], max_steps: int) -> scenarios.ScenarioConfig:
    """Hard with the learner in the opponent's seat (geometry and weapons swapped) against `mix`."""
    hard = scenarios.HARD_SCRIPTED
    return dataclasses.replace(
        hard,
        name="hard-opponent-seat",
        geometry=dataclasses.replace(hard.geometry, swap_seats=True),
        ownship_weapons=hard.opponent_weapons,
        opponent_weapons=hard.ownship_weapons,
        opponent_policy=None,
        opponent_mix=mix,
        max_steps=max_steps,
    )


def generation_config(config: OpponentConfig, generation: int) -> AirCombatConfig:
    """Generation `generation`'s experiments.aircombat config (one seed of H-PPO; hard-scripted names the
    horizon only: the scenario itself is `seat_scenario`)."""
    fields = {"max_steps": config.max_steps} if config.max_steps is not None else {}
    return preset_config(
        config.preset,
        seeds=1,
        scenario="hard-scripted",
        algo="hppo",
        curriculum=False,
        total_steps=config.steps_per_generation,
        name=f"gen{generation}",
        out_dir=str(run_root(config)),
        resume=config.resume,
        replays_per_seed=0,
        num_workers=config.num_workers,
        seed=config.seed + generation - 1,
        train={"num_envs": config.num_envs},
        **fields,
    )


def run_root(config: OpponentConfig) -> Path:
    return Path(config.out_dir) / config.name


def export_policy(params, spec) -> dict[str, np.ndarray]:
    """The actor's layers of one seed's H-PPO params (learned_pilot.LAYERS) and the action box, as numpy."""
    tree = params["params"]
    arrays = {}
    for layer in learned_pilot.LAYERS:
        node = tree
        for part in layer.split("/"):
            if part not in node:
                raise ValueError(f"export_policy: the params have no layer {layer!r} (an H-PPO actor is needed)")
            node = node[part]
        arrays[f"{layer}/kernel"] = np.asarray(node["kernel"], np.float32)
        arrays[f"{layer}/bias"] = np.asarray(node["bias"], np.float32)
    arrays["action_low"] = np.asarray(spec.continuous_low, np.float32)
    arrays["action_high"] = np.asarray(spec.continuous_high, np.float32)
    return arrays


def write_policy(path: Path, arrays: dict[str, np.ndarray], manifest: dict) -> Path:
    """The .npz (atomically) and its manifest (with the file's sha256, arrays and observation catalog)."""
    reporting.write_npz(arrays, path)
    with np.load(path) as data:
        shapes = {name: list(data[name].shape) for name in data.files}
    manifest = manifest | {
        "sha256": learned_pilot.file_sha256(path),
        "arrays": shapes,
        "parameters": int(sum(int(np.prod(s)) for s in shapes.values())),
        "observation": [p.name for p in OBSERVATION],
    }
    reporting.write_json(manifest, path.with_suffix(".json"))
    return path


def git_commit() -> dict:
    """The commit the code ran at and whether the work tree had changes (None outside a git checkout)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = (
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, check=True
            ).stdout.strip()
            != ""
        )
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": dirty}


def train_generation(config: OpponentConfig, generation: int, earlier: list[Path]) -> tuple[Path, dict]:
    """Train (or, on --resume, keep or continue) one generation; its frozen policy's path and manifest."""
    gen_config = generation_config(config, generation)
    mix = (*config.scripted, *(str(path.resolve()) for path in earlier))
    path = run_root(config) / f"gen{generation}.npz"
    run_dir = run_root(config) / gen_config.name
    if config.resume and path.is_file() and (run_dir / "summary.json").is_file():
        print(f"generation {generation}: kept ({path})")
        return path, learned_pilot.check_agreement(path)
    horizon = aircombat.target_scenario(aircombat.resolve(gen_config)).max_steps
    initial = None
    if earlier and not (config.resume and (run_dir / "checkpoints").is_dir()):
        _, initial, _ = load_run(run_root(config) / f"gen{generation - 1}", saved_config(config, generation - 1))
    began = time.perf_counter()
    against = ", ".join(Path(m).stem for m in mix)
    warm = f" (warm start from generation {generation - 1})" if initial is not None else ""
    print(f"generation {generation}: H-PPO in the opponent's seat of Hard against {against}{warm}")
    summary = aircombat.run(gen_config, scenario=seat_scenario(mix, horizon), initial_params=initial)
    resolved, best, agent = load_run(run_dir, saved_config(config, generation))
    arrays = export_policy(jax.tree.map(lambda leaf: leaf[0], best), agent.spec)
    manifest = {
        "generation": generation,
        "trained_against": [Path(m).name for m in mix],
        "warm_start": f"gen{generation - 1}" if earlier else None,
        "env_steps": int(resolved.total_steps),
        "train_seconds": round(time.perf_counter() - began, 1),
        "seed": resolved.seed,
        "aircombat_config": config_layers.flat_config(resolved),
        "validation_success_vs_mix": summary["best_val_success"][0],
        "best_chunk": summary["best_chunk"][0],
        "test_success_vs_mix": summary["test"]["success"]["mean"],
    }
    write_policy(path, arrays, manifest)
    return path, learned_pilot.check_agreement(path)


def saved_config(config: OpponentConfig, generation: int) -> dict:
    return config_layers.read_json(run_root(config) / f"gen{generation}" / "config.json")


def hard_against(opponent: Path | None, max_steps: int) -> scenarios.ScenarioConfig:
    """The real Hard scenario with `opponent`'s policy (None: the scripted pursuer) in the opponent's seat."""
    base = (
        scenarios.HARD_SCRIPTED
        if opponent is None
        else dataclasses.replace(scenarios.HARD, opponent_policy=str(opponent.resolve()))
    )
    return dataclasses.replace(base, max_steps=max_steps)


def measure(config: OpponentConfig, generations: list[Path], max_steps: int) -> dict:
    """The strength table (module docstring): {opponent: {ownship: tally with its Wilson interval}}."""
    test_seeds = [evaluation_seed(aircombat.TEST_POOL) + i for i in range(config.test_episodes)]
    opponents = {f"gen{g}": path for g, path in enumerate(generations, 1)} | {SCRIPTED_OPPONENT: None}
    ownships = {name: name for name in OWNSHIPS} | {f"gen{g}": str(p.resolve()) for g, p in enumerate(generations, 1)}
    table = {}
    for opponent, path in opponents.items():
        scenario, table[opponent] = hard_against(path, max_steps), {}
        for ownship, pilot in ownships.items():
            tally = duels.tally(duels.fly_many(scenario, pilot, test_seeds, config.num_workers))
            tally["win_rate_ci95"] = wilson(tally["wins"], tally["episodes"])
            table[opponent][ownship] = tally
        line = "  ".join(f"{o} {t['win_rate']:.2f}" for o, t in table[opponent].items())
        print(f"  {opponent} (opponent seat) win rate against: {line}")
    return {
        "test_seeds": [test_seeds[0], test_seeds[-1]],
        "episodes_per_pairing": config.test_episodes,
        "max_steps": max_steps,
        "table": table,
    }


def strength_table(strength: dict) -> str:
    """The strength table as markdown: a row per opponent, a column per ownship, each cell the opponent's win rate
    with its Wilson 95 % interval and the wins by kill / by the ownship's crash / losses / draws."""
    table = strength["table"]
    ownships = list(next(iter(table.values())))
    lines = ["| opponent \\ ownship | " + " | ".join(ownships) + " |", "|---" * (len(ownships) + 1) + "|"]
    for opponent_name, row in table.items():
        cells = []
        for ownship in ownships:
            t = row[ownship]
            low, high = t["win_rate_ci95"]
            cells.append(
                f"{t['win_rate']:.2f} [{low:.2f}, {high:.2f}] ({t['wins_by_kill']}/{t['wins_by_crash']}/"
                f"{t['losses']}/{t['draws']})"
            )
        lines.append(f"| {opponent_name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_replays(config: OpponentConfig, policy: Path, max_steps: int, directory: Path) -> list[dict]:
    """ACMI + PNG of the last generation's fights against the scripted pursuer's ownship: a win and a loss where
    both occur among the test seeds, else the first ones."""
    if config.replays == 0:
        return []
    scenario = hard_against(policy, max_steps)
    first = evaluation_seed(aircombat.TEST_POOL)
    fights = [duels.fly(scenario, "pursuer", first + i) for i in range(config.test_episodes)]
    picked = aircombat.pick_replays([{"success": duels.outcome(f) == "win"} for f in fights], config.replays)
    directory.mkdir(parents=True, exist_ok=True)
    records = []
    for index in picked:
        fight = duels.fly(scenario, "pursuer", first + index, record=True)
        result = duels.outcome(fight)
        stem = f"{policy.stem}-vs-pursuer-test{index:03d}-{result}"
        title = f"{policy.stem} (opponent) vs scripted pursuer ownship, test {index}: {result} ({fight['end_cause']})"
        write_acmi(directory / f"{stem}.acmi", fight["frames"], title=title)
        plot_tracks(directory / f"{stem}.png", fight["frames"], title=title)
        records.append({"test_episode": index, "file": stem, "end_cause": fight["end_cause"], "outcome": result})
    return records


def copy_policy(policy: Path, destination: Path, manifest: dict) -> Path:
    """`policy`'s arrays written to `destination` (.npz) with `manifest` (write_policy adds the sha256 and the
    catalogs), checked against each other (`--ship`: destination = sims/aircombat/learned_pursuer.npz)."""
    with np.load(policy) as data:
        arrays = {name: data[name] for name in data.files}
    write_policy(destination, arrays, manifest)
    learned_pilot.check_agreement(destination)
    return destination


def run(config: OpponentConfig, argv: list[str] | None = None) -> dict:
    """Every generation, the strength table, the replays, the manifest; returns the manifest."""
    config = check(config)
    began = time.perf_counter()
    root = run_root(config)
    root.mkdir(parents=True, exist_ok=True)
    generations, manifests = [], []
    generation_seconds = []
    for generation in range(1, config.generations + 1):
        generation_began = time.perf_counter()
        path, manifest = train_generation(config, generation, list(generations))
        generations.append(path)
        manifests.append(manifest)
        generation_seconds.append(time.perf_counter() - generation_began)
        left = chunk_loop.format_seconds(chunk_loop.eta(generation_seconds, config.generations - generation))
        elapsed = chunk_loop.format_seconds(time.perf_counter() - began)
        print(f"generation {generation}/{config.generations} done: {elapsed} elapsed, ETA {left}")
    max_steps = manifests[-1]["aircombat_config"]["max_steps"] or scenarios.HARD.max_steps
    print(f"strength over {config.test_episodes} test seeds per pairing")
    strength = measure(config, generations, max_steps)
    reporting.write_json(strength, root / "strength.json")
    print(strength_table(strength))
    replays = write_replays(config, generations[-1], max_steps, root / "replays")
    command = "python -m experiments.opponent" + "".join(f" {arg}" for arg in (sys.argv[1:] if argv is None else argv))
    final = {
        "name": "learned pursuer",
        "command": command,
        "config": dataclasses.asdict(config),
        **git_commit(),
        "algo": "hppo",
        "seat": "Hard's opponent seat (Geometry.swap_seats)",
        "controls": "raw stick: a_c through env.controls_from_action, as the ownship",
        "policy": "sampled",
        "generations": [
            {
                k: m[k]
                for k in (
                    "generation",
                    "trained_against",
                    "warm_start",
                    "env_steps",
                    "train_seconds",
                    "seed",
                    "validation_success_vs_mix",
                    "test_success_vs_mix",
                )
            }
            for m in manifests
        ],
        "budget_env_steps": int(sum(m["env_steps"] for m in manifests)),
        "strength": strength,
        "replays": replays,
        "aircombat_config_last": manifests[-1]["aircombat_config"],
        "total_seconds": round(time.perf_counter() - began, 1),
    }
    copy_policy(generations[-1], root / "learned_pursuer.npz", final)
    if config.ship:
        print(f"shipped: {copy_policy(generations[-1], SHIPPED, final)}")
    return final


def main(argv: list[str] | None = None) -> dict:
    """The command line; a bad config exits 2, a failed simulator pool or a non-finite loss 1."""
    parse = lambda: tyro.cli(OpponentConfig, args=argv, description=__doc__)  # noqa: E731
    errors = (NonFiniteError, WorkerError, PoolTimeoutError, FileNotFoundError)
    return config_layers.run_cli("experiments.opponent", lambda config: run(config, argv), parse, errors)


if __name__ == "__main__":
    main()
