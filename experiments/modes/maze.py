"""What TART's codes mean: branch the same states by option and by code and show what follows (Fig. 1, Fig. 5b).

    python -m experiments.modes --run runs/maze-medium-tart
    python -m experiments.modes --run runs/table1-maze/maze-medium-tart runs/table1-maze/maze-medium-tart-no-nce
    python -m experiments.modes --run runs/aircombat-easy-tart --states 16

For each run directory (experiments.maze's or experiments.aircombat's, of the PPO family: TART, an ablation) and
each seed's best checkpoint: play `--states` test episodes with the policy (`--policy`, sampled by default) and
keep one state of each (a
quarter of them the start state, the rest at a step drawn from [1, --max-branch-time]); from each state, branch:

- **by option**: force a_d (maze: NoOp, Penetration, Boost; air combat: NoOp, missile, gun, countermeasure; only
  those the mask allows there) at the branch step;
- **by code**: force each codebook index at the branch step (and the next --code-steps - 1 steps), a_d the policy's;

then let the policy act for `--steps` steps. Branches share every random number (tart_jax/branching.py),
so what differs between them is the intervention's doing. Two rollouts of the sampled policy with nothing forced
give the floor that chance alone reaches, and --samples draws of pi_c at the branch step its noise. A maze state
branches by copying its pytree; a JSBSim flight cannot be copied, so each air-combat branch replays the episode's
seed and actions to the branch point, checked bit for bit (experiments/modes/aircombat.py).
The numbers (experiments/modes/metrics.py has their definitions): the multi-modality index, the share of states
where two codes (options) end differently (maze: in different cells; air combat: a kill against none, a launch
against none, ...), the causal-dependency gap.

Outputs in `<run>/modes/` (or `--out-dir/<run name>/`): modes.json (per seed and mean +- std across seeds, the
settings), modes.npz (every branch's arrays), and for the states whose branches end most differently
branches_codes_<i>.png and branches_options_<i>.png (maze: the paths on the layout, one colour per code /
option; air combat: the 3-D tracks from the branch point with launches and countermeasures marked, and
branches_*_<i>.acmi, every branch a separate set of Tacview objects).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs_jax.maze as maze
from envs_jax.maze import render
from experiments.harness import checkpointing, config_layers, reporting, seeds
from experiments.harness.config_layers import ConfigError
from experiments.harness.progress import restore_best_params
from experiments.maze.config import ExperimentConfig, resolve
from experiments.modes import aircombat as modes_aircombat
from experiments.modes import metrics as modes_metrics
from tart_jax import branching, ppo, tart
from tart_jax.baselines import OFF_POLICY_ALGORITHMS

OPTION_NAMES = ("NoOp", "Penetration", "Boost")


@dataclasses.dataclass(frozen=True)
class ModesConfig:
    """Which runs to branch and how."""

    run: tuple[Path, ...]  # run directories (experiments.maze's or experiments.aircombat's, with checkpoints)
    states: int = 64  # branch states per seed (test episodes, one state each)
    # the non-start states lie at a step drawn uniformly from [1, max_branch_time] (None: maze 40, air combat 300
    # agent steps = 30 s)
    max_branch_time: int | None = None
    steps: int | None = None  # steps each branch is rolled out for (None: maze 16, air combat 100 = 10 s)
    code_steps: int = 1  # steps the code is forced for (the branch step and the following code_steps - 1)
    # the policy that plays the test episodes and the branches: sampled (experiments.maze's evaluation default:
    # a greedy maze policy that heads into a wall sees the same observation again and stays there to the horizon)
    # or greedy. Sampled branches share their random numbers, so forcing nothing replays the original
    policy: Literal["sample", "greedy"] = "sample"
    samples: int = 64  # draws of a_c from pi_c at the branch step (the sampling spread)
    pictures: int = 3  # states drawn per kind of branch
    seed: int = 0  # root of the states' keys (the same states for every run of the same difficulty / scenario)
    out_dir: Path | None = None  # None: each run's own <run>/modes/


DOMAIN_DEFAULTS = {"maze": {"steps": 16, "max_branch_time": 40}, "aircombat": {"steps": 100, "max_branch_time": 300}}


def check(config: ModesConfig) -> None:
    """ConfigError naming the first bad field."""
    if not config.run:
        raise ConfigError("--run needs at least one run directory")
    config_layers.check_at_least(
        1,
        states=config.states,
        max_branch_time=config.max_branch_time,
        steps=config.steps,
        code_steps=config.code_steps,
        pictures=config.pictures,
    )
    config_layers.check_at_least(2, samples=config.samples)
    if config.steps is not None and config.code_steps > config.steps:
        raise ConfigError(f"code_steps ({config.code_steps}) must be <= steps ({config.steps})")


def for_domain(config: ModesConfig, domain: str) -> ModesConfig:
    """The config with the domain's defaults where steps or max_branch_time were left None."""
    defaults = DOMAIN_DEFAULTS[domain]
    config = dataclasses.replace(config, **{k: v for k, v in defaults.items() if getattr(config, k) is None})
    if config.code_steps > config.steps:
        raise ConfigError(f"code_steps ({config.code_steps}) must be <= steps ({config.steps})")
    return config


def read_saved(run_dir: Path) -> dict:
    """A run directory's config.json, refused (ConfigError) where nothing can be branched: no config, an
    off-policy baseline, no checkpoint."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ConfigError(f"{path} does not exist: --run takes a run directory of experiments.maze or .aircombat")
    saved = config_layers.read_json(path)
    if saved.get("algo") in OFF_POLICY_ALGORITHMS:
        raise ConfigError(
            f"{run_dir} is a {saved['algo']} run: experiments.modes needs a PPO-family run (TART, an ablation, H-PPO)"
        )
    if not checkpointing.has_checkpoints(Path(run_dir) / "checkpoints"):
        raise ConfigError(f"{run_dir}/checkpoints holds no checkpoint: nothing trained to branch")
    return saved


def load_run(run_dir: Path, saved: dict) -> tuple[ExperimentConfig, dict]:
    """(the maze run's resolved config, its best params per seed (seed axis first)) from config.json and
    checkpoints/."""
    config = config_layers.config_from_saved(ExperimentConfig, saved, Path(run_dir) / "config.json")
    config = resolve(dataclasses.replace(config, num_devices=1, layered=True))
    env, train_params = maze.make(config.difficulty, split="train")
    init, _ = ppo.make_train(config.train, env, train_params)
    template = jax.eval_shape(jax.vmap(init), seeds.seed_keys(config, 0))
    return config, restore_best_params(Path(run_dir) / "checkpoints", template)


def record(env_state) -> dict:
    """What a branch keeps per step: the agent's cell and the option counters (its executed options)."""
    return {"agent": env_state.agent_pos, "options_used": env_state.options_used}


def make_branchers(config: ModesConfig, run: ExperimentConfig):
    """Jitted (collect, branch rollout, sampled rollout, one sampled step) on the run's test layouts."""
    env, params = maze.make(run.difficulty, split="test")
    train, greedy = run.train, config.policy == "greedy"
    collect = branching.make_collect(train, env, params, config.states, config.max_branch_time, greedy)
    branch = branching.make_rollout(train, env, params, config.steps, record, deterministic=greedy)
    sampled = branching.make_rollout(train, env, params, config.steps, record, deterministic=False)
    sampled_step = branching.make_rollout(train, env, params, 1, record, deterministic=False)
    rollouts = [jax.jit(rollout, static_argnums=(3, 4)) for rollout in (branch, sampled, sampled_step)]
    return env, params, (jax.jit(collect), *rollouts)


def branch_times(config: ModesConfig, key: jax.Array) -> np.ndarray:
    """(N,) int32: 0 for the first quarter (start states), the rest uniform in [1, max_branch_time]."""
    times = np.array(jax.random.randint(key, (config.states,), 1, config.max_branch_time + 1), np.int32)
    times[: config.states // 4] = 0
    return times


def branch_seed(config: ModesConfig, run: ExperimentConfig, branchers, params, times: np.ndarray) -> dict:
    """One seed's branches from the same states (config.seed's episodes, branched at `times`): numpy arrays for
    modes_metrics and the pictures."""
    env, _, (collect, branch, sampled, sampled_step) = branchers
    train, num = run.train, config.states
    episodes_key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1)
    reset_keys, streams = branching.episode_keys(episodes_key, num)
    point = collect(params, reset_keys, streams, jnp.asarray(times))
    mask = np.asarray(point.obs["action_mask"])
    num_options, num_codes = env.num_actions, (train.num_codes if train.use_vq else 0)

    # the branches of every state at once: [own, option 0..A-1, code 0..M-1] per state, on one key stream
    per_state = 1 + num_options + num_codes
    option = np.concatenate([[-1], np.arange(num_options), np.full(num_codes, -1)]).astype(np.int32)
    code = np.concatenate([np.full(1 + num_options, -1), np.arange(num_codes)]).astype(np.int32)
    intervention = tart.Intervention(jnp.asarray(np.tile(option, num)), jnp.asarray(np.tile(code, num)))
    out = jax.device_get(branch(params, branching.repeat_points(point, per_state), intervention, 1, config.code_steps))
    shaped = jax.tree.map(lambda x: np.swapaxes(x.reshape((x.shape[0], num, per_state, *x.shape[2:])), 0, 1), out)

    def branches(rows: slice, prefix: str) -> dict:  # (N, R, ...) of the branches in `rows`
        return {
            f"{prefix}_actions": np.swapaxes(shaped["continuous"][:, :, rows], 1, 2)[:, :, : train.history_len],
            f"{prefix}_alive": np.swapaxes(shaped["alive"][:, :-1, rows], 1, 2)[:, :, : train.history_len],
            f"{prefix}_end": shaped["frames"]["agent"][:, -1, rows],
            f"{prefix}_path": np.swapaxes(shaped["frames"]["agent"][:, :, rows], 1, 2),
            f"{prefix}_options_used": np.swapaxes(shaped["frames"]["options_used"][:, :, rows], 1, 2),
        }

    result = {
        "valid": np.asarray(point.alive),
        "mask": mask,
        "time": np.asarray(point.time),
        "layout": np.asarray(point.env_state.layout),
        "goal": np.asarray(point.env_state.goal),
        **branches(slice(1, 1 + num_options), "option"),
    }
    if num_codes:
        result |= branches(slice(1 + num_options, per_state), "code")
    own_codes = shaped["code_index"][:, :, 0]  # (N, T) the policy's own choices along its unforced branch
    own_alive = shaped["alive"][:, :-1, 0]
    result["used_codes"] = np.bincount(own_codes[own_alive], minlength=max(num_codes, 1))[:num_codes] > 0

    # two sampled rollouts per state with nothing forced, on streams of their own: the floor chance reaches
    floor_point = _restream(branching.repeat_points(point, 2), salt=1)
    floor = jax.device_get(sampled(params, floor_point, branching.no_intervention(2 * num), 0, 0))
    floor = jax.tree.map(lambda x: np.swapaxes(x.reshape((x.shape[0], num, 2, *x.shape[2:])), 0, 1), floor)
    result |= {
        "floor_actions": np.swapaxes(floor["continuous"], 1, 2)[:, :, : train.history_len],
        "floor_alive": np.swapaxes(floor["alive"][:, :-1], 1, 2)[:, :, : train.history_len],
        "floor_end": floor["frames"]["agent"][:, -1],
    }

    # pi_c's own noise at the branch step: a_d and the code fixed to the greedy branch's, a_c resampled
    own_option = np.repeat(shaped["option"][:, 0, 0], config.samples)
    own_code = np.repeat(own_codes[:, 0], config.samples) if num_codes else np.full(num * config.samples, -1)
    forced = tart.Intervention(jnp.asarray(own_option, jnp.int32), jnp.asarray(own_code, jnp.int32))
    samples_point = _restream(branching.repeat_points(point, config.samples), salt=2)
    drawn = jax.device_get(sampled_step(params, samples_point, forced, 1, 1))["continuous"][0]
    result["samples"] = drawn.reshape((num, config.samples, -1))
    return result


def _restream(point: branching.BranchPoint, salt: int) -> branching.BranchPoint:
    """The points with key streams of their own (folded with `salt` and each row's index): each row draws afresh."""
    rows = jnp.arange(point.time.shape[0])
    streams = jax.vmap(lambda stream, row: jax.random.fold_in(jax.random.fold_in(stream, salt), row))(
        point.stream, rows
    )
    return point._replace(stream=streams)


# the summary's rows, in this order: (key, what it is)
ROWS = (
    ("states", "branch states (episodes still running there)"),
    ("codes_used", "codes the policy chose itself along its branches"),
    ("multimodality_index", "a_c spread across used codes / pi_c's sampling spread"),
    ("action_spread_codes", "a_c spread across used codes at the branch step"),
    ("sampling_spread", "a_c spread of pi_c's own samples (code fixed)"),
    ("outcome_share_codes", "share of states where two used codes end differently (maze: cells)"),
    ("distinct_cells_codes", "distinct ends across used codes"),
    ("multimodality_index_all_codes", "the index over all codes, used or not"),
    ("end_position_spread_codes_m", "air combat: spread of the ownship's end positions across used codes (m)"),
    ("end_position_spread_options_m", "the same across allowed options (m)"),
    ("end_position_spread_floor_m", "the same between two sampled rollouts, nothing forced (m)"),
    ("outcome_share_codes_all_codes", "the outcome share over all codes"),
    ("outcome_share_options", "share of states (>= 2 options allowed) where two options end differently"),
    ("outcome_share_floor", "share where two sampled rollouts, nothing forced, end differently"),
    ("causal_gap_options", "mean L2 distance of the next K a_c between option branches"),
    ("causal_gap_codes", "the same between code branches"),
    ("resampling_distance", "the same between two sampled rollouts, nothing forced"),
)


def branch_maze_run(config: ModesConfig, run_dir: Path, saved: dict, out_dir: Path, times: np.ndarray):
    """(per-seed numbers, arrays for modes.npz, pictures) of a maze run."""
    run, best_params = load_run(run_dir, saved)
    branchers = make_branchers(config, run)
    walls = np.asarray(branchers[1].walls)
    per_seed, arrays, pictures = [], {}, []
    for index in range(run.seeds):
        params = jax.tree.map(lambda leaf, i=index: leaf[i], best_params)
        branches = branch_seed(config, run, branchers, params, times)
        per_seed.append(modes_metrics.seed_metrics(branches, branches["used_codes"]))
        arrays |= {f"seed{index}_{name}": value for name, value in branches.items()}
        if index == 0:
            pictures = draw(config, run, branches, walls, out_dir)
    return per_seed, arrays, pictures


def analyze(config: ModesConfig, run_dir: Path) -> dict:
    """Branch every seed of one run (maze or air combat); write its outputs; returns its summary (modes.json)."""
    began = time.perf_counter()
    saved = read_saved(run_dir)
    domain = "aircombat" if "scenario" in saved else "maze"
    config = for_domain(config, domain)
    out_dir = (Path(config.out_dir) / Path(run_dir).name) if config.out_dir else Path(run_dir) / "modes"
    config_layers.check_output_dir(out_dir)
    times = branch_times(config, jax.random.PRNGKey(config.seed))
    if domain == "aircombat":
        per_seed, arrays, pictures = modes_aircombat.branch_run(config, run_dir, saved, out_dir, times)
    else:
        per_seed, arrays, pictures = branch_maze_run(config, run_dir, saved, out_dir, times)
    names = [name for name, _ in ROWS if name in per_seed[0]]
    summary = {
        "run": str(run_dir),
        "domain": domain,
        "algo": saved["algo"],
        "scenario": saved.get("scenario", saved.get("difficulty")),
        "seeds": len(per_seed),
        "settings": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in dataclasses.asdict(config).items()
            if k not in ("run", "out_dir")
        },
        "mean": {name: modes_metrics.nanmean([m[name] for m in per_seed]) for name in names},
        "std": {name: nanstd([m[name] for m in per_seed]) for name in names},
        "per_seed": per_seed,
        "pictures": [str(path) for path in pictures],
        "seconds": time.perf_counter() - began,
    }
    reporting.write_npz(arrays, out_dir / "modes.npz")
    reporting.write_json(summary, out_dir / "modes.json")
    return summary


def nanstd(values: list[float]) -> float:
    """The standard deviation of the finite values (NaN when there is none, without numpy's warning)."""
    finite = np.asarray(values, np.float64)[np.isfinite(np.asarray(values, np.float64))]
    return float(finite.std()) if finite.size else float("nan")


def draw(config: ModesConfig, run: ExperimentConfig, branches: dict, walls: np.ndarray, out_dir: Path) -> list[Path]:
    """The branches of the states whose branches end in the most different cells, one PNG per state and kind."""
    written = []
    kinds = [
        (
            "options",
            [OPTION_NAMES[i] if i < len(OPTION_NAMES) else f"option {i}" for i in range(branches["mask"].shape[1])],
            branches["mask"],
        )
    ]
    if "code_path" in branches:
        codes = np.broadcast_to(branches["used_codes"], (len(branches["valid"]), len(branches["used_codes"])))
        kinds.insert(0, ("codes", [f"code {m}" for m in range(codes.shape[1])], codes))
    for kind, labels, chosen in kinds:
        distinct = modes_metrics.distinct_outcomes(branches[f"{kind[:-1]}_end"], chosen)
        order = np.lexsort((np.arange(len(distinct)), -np.where(branches["valid"], distinct, -1)))
        for rank, state in enumerate(order[: config.pictures]):
            paths = branches[f"{kind[:-1]}_path"][state]
            used = branches[f"{kind[:-1]}_options_used"][state]
            drawn = [(labels[r], paths[r], render.executed_options(used[r])) for r in np.flatnonzero(chosen[state])]
            title = (
                f"{run.name}: {kind} forced at step {int(branches['time'][state])} of a test episode "
                f"(layout {int(branches['layout'][state])}), then {config.steps} {config.policy}d steps: "
                f"{int(distinct[state])} different end cells"
            )
            written.append(
                render.render_branches(
                    walls[int(branches["layout"][state])],
                    drawn,
                    paths[0, 0],
                    branches["goal"][state],
                    path_to_png=out_dir / f"branches_{kind}_{rank}.png",
                    title=title,
                )
            )
    return written


def print_table(summaries: list[dict]) -> None:
    """The rows of ROWS, one column per run (mean +- std across seeds)."""
    names = [Path(s["run"]).name for s in summaries]
    width = max(26, *(len(name) for name in names))
    print(f"{'':<31}" + "".join(f"{name:>{width}}" for name in names))
    for key, meaning in ROWS:
        if not any(key in s["mean"] for s in summaries):
            continue
        cells = [f"{s['mean'][key]:.3f} ± {s['std'][key]:.3f}" if key in s["mean"] else "n/a" for s in summaries]
        print(f"{key:<31}" + "".join(f"{cell:>{width}}" for cell in cells) + f"   {meaning}")


def run(config: ModesConfig) -> list[dict]:
    """Every run of config.run, then the side-by-side table; returns the summaries."""
    check(config)
    summaries = []
    for run_dir in config.run:
        summary = analyze(config, Path(run_dir))
        out = Path(summary["pictures"][0]).parent if summary["pictures"] else run_dir
        print(f"{run_dir}: {summary['seeds']} seeds branched in {summary['seconds']:.1f} s, wrote {out}/modes.json")
        summaries.append(summary)
    print_table(summaries)
    return summaries


def main(argv: list[str] | None = None) -> list[dict]:
    """The command line; a bad argument or run directory exits 2 naming it."""
    parse = lambda: tyro.cli(ModesConfig, args=argv, description=__doc__)  # noqa: E731
    return config_layers.run_cli("experiments.modes", run, parse)


if __name__ == "__main__":
    main()
