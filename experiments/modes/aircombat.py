"""The air-combat half of experiments.modes: JSBSim cannot copy a flight in place, so a branch replays it.

For test episode i (the seed experiments.aircombat's test pool gives env i: `evaluation_seed(TEST_POOL) + i`) the
policy (`--policy`) flies one in-process `AirCombatEnv` up to the branch time, recording its actions, observations,
masks, memory and a fingerprint of the state (both aircraft's positions, velocities, attitudes and airspeeds and
every missile's position and velocity, as info reports them). Then one fresh env per branch is reset with the
same seed and replays the recorded actions (the env is bitwise repeatable for a seed: Aircraft.rebuild), each
replay's fingerprint checked equal to the recorded one bit for bit (`replay_to`, RuntimeError otherwise), and
the branches fly on in lockstep: one batched policy call per step, each branch with its own intervention.

A branch's outcome is (how the episode ended, or still flying; the ownship's missiles, countermeasures and gun
shots during the branch), so "two codes lead to different outcomes" means a kill against no kill, a launch
against none, and so on. The numbers are experiments/modes/metrics.py's, plus the spread of the ownship's end
positions (metres).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.aircombat.config import AirCombatConfig
from experiments.aircombat.session import TEST_POOL, load_run, target_scenario
from experiments.modes import metrics as modes_metrics
from sims.aircombat import replay
from sims.aircombat.env import END_CAUSES, AirCombatEnv
from sims.aircombat.host_env import ACTION_MASK, FEATURES, evaluation_seed
from tart_jax import branching, tart
from tart_jax import evaluate as evaluation

OPTION_NAMES = ("NoOp", "missile", "gun", "countermeasure")
OUTCOMES = ("", *END_CAUSES)  # "" = still flying at the branch's end


def fingerprint(info: dict) -> np.ndarray:
    """The state's quantities info reports, float64: both aircraft, then every missile."""
    parts = []
    for name in replay.AIRCRAFT:
        side = info[name]
        parts += [
            side["position_m"],
            side["velocity_mps"],
            [side["roll_rad"], side["pitch_rad"], side["heading_rad"], side["airspeed_mps"]],
        ]
    for missile in info["missiles"]:
        parts += [missile["position_m"], missile["velocity_mps"]]
    return np.concatenate([np.asarray(part, np.float64).ravel() for part in parts])


def policy_obs(obs: np.ndarray, info: dict) -> dict:
    """The learner's observation of one env (PoolHostEnv's layout): features and the mask of the next action."""
    return {FEATURES: np.asarray(obs, np.float32), ACTION_MASK: np.asarray(info["action_mask"], bool)}


def replay_to(env: AirCombatEnv, seed: int, actions: list, expected: np.ndarray | None = None):
    """Reset `env` with `seed` and step `actions`; (obs, info) after them. With `expected` (the recorded
    fingerprint there) a RuntimeError unless the replayed state equals it bit for bit."""
    obs, info = env.reset(seed=seed)
    for step, action in enumerate(actions):
        obs, _, terminated, truncated, info = env.step(action)
        if (terminated or truncated) and step < len(actions) - 1:
            raise RuntimeError(f"replay of seed {seed} ended at step {step + 1} of {len(actions)}")
    if expected is not None and not np.array_equal(fingerprint(info), expected):
        raise RuntimeError(f"replay of seed {seed} to step {len(actions)} did not reproduce the recorded state")
    return obs, info


class Flight:
    """The policy's batched decisions (jitted once per batch size and mode) for one seed's params."""

    def __init__(self, agent, params, config: AirCombatConfig):
        self.agent, self.params, self.config = agent, params, config
        self.decide = jax.jit(branching.act_each, static_argnums=(0, 7))

    def act(self, obs: list[dict], memory, keys, deterministic: bool, intervention: tart.Intervention, start):
        batch = {name: jnp.asarray(np.stack([o[name] for o in obs])) for name in obs[0]}
        return jax.device_get(
            self.decide(
                self.agent,
                self.params,
                batch,
                memory[0],
                memory[1],
                jnp.asarray(start),
                keys,
                deterministic,
                intervention,
            )
        )


def step_key(seed: int, step: int, row: int | None = None) -> jax.Array:
    """The key of step `step` of test episode `seed`: one stream for the episode and all its branches (row None),
    streams of their own for the floor's rollouts (row 0, 1)."""
    root = jax.random.PRNGKey(seed)
    return jax.random.fold_in(root if row is None else jax.random.fold_in(jax.random.fold_in(root, 2**20), row), step)


def fly_to_branch(flight: Flight, env: AirCombatEnv, seed: int, branch_time: int, greedy: bool = True):
    """The policy (`greedy`, or sampled with step t's key `step_key(seed, t)`) from reset to `branch_time`: (actions,
    obs dict there, memory there, fingerprint there, still flying there)."""
    obs, info = env.reset(seed=seed)
    memory = jax.device_get(evaluation.tart_memory(flight.config.train, 1))
    actions, start = [], True
    for step in range(branch_time):
        keys = step_key(seed, step)[None]
        decision = flight.act([policy_obs(obs, info)], memory, keys, greedy, branching.no_intervention(1), [start])
        action = (int(decision["option"][0]), np.asarray(decision["continuous"][0], np.float64))
        memory, start = (decision["z_window"][:, 1:], decision["torso_state"]), False
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return actions, None, None, None, False
    return actions, policy_obs(obs, info), memory, fingerprint(info), True


def outcome(cause: str, used: dict) -> list[int]:
    """A branch's outcome as integers: its end cause (OUTCOMES' index), then the ownship's missiles, gun shots and
    countermeasures during the branch."""
    index = OUTCOMES.index(cause) if cause in OUTCOMES else len(OUTCOMES)
    return [index, used["missile"], used["gun"], used["countermeasure"]]


def branch_state(flight: Flight, envs: list[AirCombatEnv], seed: int, branch_time: int, settings) -> dict | None:
    """Every branch of one state (None where the episode ended before the branch time): arrays for
    modes_metrics.seed_metrics of one state (no state axis) and each branch's frames for the pictures.

    Branches: [the policy's own, option 0..A-1, code 0..M-1] on the episode's key stream, then 2 sampled with
    nothing forced on streams of their own; the first A + M + 1 compute in one batch, the 2 in another, every step
    (ended branches ride along, their outputs unused).
    """
    train = flight.config.train
    greedy = settings.policy == "greedy"
    actions, obs, memory, expected, alive = fly_to_branch(flight, envs[0], seed, branch_time, greedy)
    if not alive:
        return None
    num_options, num_codes = len(OPTION_NAMES), (train.num_codes if train.use_vq else 0)
    options = [-1, *range(num_options), *[-1] * num_codes, -1, -1]
    codes = [-1, *[-1] * num_options, *range(num_codes), -1, -1]
    branch_rows = np.arange(1 + num_options + num_codes)
    rows = len(options)
    states = [replay_to(env, seed, actions, expected) for env in envs[:rows]]
    observations = [policy_obs(o, i) for o, i in states]
    frames = [[replay.frame_from_info(i)] for _, i in states]
    branch_memory, memory = memory, tuple(np.repeat(m, rows, axis=0) for m in memory)
    actions_c = np.zeros((rows, settings.steps, 4))
    flying = np.ones((rows, settings.steps + 1), bool)
    used = [{"missile": 0, "gun": 0, "countermeasure": 0} for _ in range(rows)]
    causes, codes_chosen = [""] * rows, []
    root = jax.random.PRNGKey(seed)
    for step in range(settings.steps):
        flying[:, step + 1] = flying[:, step]
        if not flying[:, step].any():
            break
        for batch, floor in ((branch_rows, False), (np.arange(len(branch_rows), rows), True)):
            forced = tart.Intervention(
                jnp.asarray([options[r] if step == 0 else -1 for r in batch], jnp.int32),
                jnp.asarray([codes[r] if step < settings.code_steps else -1 for r in batch], jnp.int32),
            )
            keys = jnp.stack(
                [step_key(seed, branch_time + step, r - len(branch_rows) if floor else None) for r in batch]
            )
            decision = flight.act(
                [observations[r] for r in batch],
                tuple(m[batch] for m in memory),
                keys,
                greedy and not floor,
                forced,
                [branch_time + step == 0] * len(batch),
            )
            memory[0][batch], memory[1][batch] = decision["z_window"][:, 1:], decision["torso_state"]
            if not floor and flying[0, step]:  # the policy's own branch: its choices
                codes_chosen.append(int(decision["code_index"][0]))
            if not floor and step == 0:
                first = (int(decision["option"][0]), int(decision["code_index"][0]))
            for position, r in enumerate(batch):
                if not flying[r, step]:
                    continue
                action = (int(decision["option"][position]), np.asarray(decision["continuous"][position], np.float64))
                actions_c[r, step] = action[1]
                o, _, terminated, truncated, info = envs[r].step(action)
                observations[r] = policy_obs(o, info)
                frames[r].append(replay.frame_from_info(info))
                for side, option in frames[r][-1]["options"]:
                    used[r][option] += side == "ownship"
                if terminated or truncated:
                    flying[r, step + 1], causes[r] = False, info["episode"]["end_cause"]
    samples = pi_c_samples(flight, obs, branch_memory, branch_time == 0, first, settings.samples, root)
    ends = np.array([outcome(cause, u) for cause, u in zip(causes, used, strict=True)])
    positions = np.array([f[-1]["ownship"]["position_m"] for f in frames])
    window = slice(0, train.history_len)
    parts = {"option": slice(1, 1 + num_options), "floor": slice(rows - 2, rows)}
    if num_codes:
        parts["code"] = slice(1 + num_options, 1 + num_options + num_codes)
    result = {
        "valid": True,
        "mask": obs[ACTION_MASK],
        "time": branch_time,
        "samples": samples,
        "own_codes": np.asarray(codes_chosen),
        "frames": frames,
    }
    for prefix, part in parts.items():
        result |= {
            f"{prefix}_actions": actions_c[part, window],
            f"{prefix}_alive": flying[part, window],
            f"{prefix}_end": ends[part],
            f"{prefix}_position": positions[part],
        }
    return result


def pi_c_samples(flight: Flight, obs: dict, memory, start: bool, first: tuple[int, int], num: int, key) -> np.ndarray:
    """(num, D) a_c drawn from pi_c at the branch state with a_d and the code the policy chose there."""
    forced = tart.Intervention(jnp.full(num, first[0], jnp.int32), jnp.full(num, first[1], jnp.int32))
    repeated = tuple(np.repeat(m, num, axis=0) for m in memory)
    keys = jax.random.split(jax.random.fold_in(key, 2**21), num)
    return flight.act([obs] * num, repeated, keys, False, forced, [start] * num)["continuous"]


def stack_states(states: list[dict | None]) -> dict:
    """The states' arrays stacked (N, ...), an ended state zero-filled with valid False."""
    template = next((state for state in states if state is not None), None)
    if template is None:
        raise RuntimeError("every test episode ended before its branch time: lower --max-branch-time")
    names = [name for name in template if name != "frames"]
    filled = [
        state if state is not None else {name: np.zeros_like(template[name]) for name in names} for state in states
    ]
    stacked = {name: np.stack([np.asarray(state[name]) for state in filled]) for name in names if name != "own_codes"}
    stacked["valid"] = np.array([state is not None for state in states])
    return stacked


def branch_run(config, run_dir: Path, saved: dict, out_dir: Path, times: np.ndarray) -> tuple[list, dict, list]:
    """(per-seed numbers, arrays for modes.npz, pictures) of an air-combat run: `config` is experiments.modes'
    ModesConfig with steps and max_branch_time resolved, `times` (N,) the branch times."""
    run, best_params, agent = load_run(run_dir, saved)
    train = run.train
    num_codes = train.num_codes if train.use_vq else 0
    envs = [AirCombatEnv(target_scenario(run)) for _ in range(1 + len(OPTION_NAMES) + num_codes + 2)]
    per_seed, arrays, pictures = [], {}, []
    for index in range(run.seeds):
        flight = Flight(agent, jax.tree.map(lambda leaf, i=index: leaf[i], best_params), run)
        states = [
            branch_state(flight, envs, evaluation_seed(TEST_POOL) + i, int(t), config) for i, t in enumerate(times)
        ]
        branches = stack_states(states)
        own = np.concatenate([s["own_codes"] for s in states if s is not None])
        used = np.bincount(own, minlength=max(num_codes, 1))[:num_codes] > 0
        metrics = modes_metrics.seed_metrics(branches, used)
        valid = branches["valid"]
        kinds = {"options": branches["mask"][valid], "floor": np.ones((int(valid.sum()), 2), bool)}
        if num_codes:
            kinds["codes"] = np.broadcast_to(used, (int(valid.sum()), num_codes))
        for kind, chosen in kinds.items():
            positions = branches[f"{kind.rstrip('s')}_position"][valid]
            metrics[f"end_position_spread_{kind}_m"] = modes_metrics.nanmean(modes_metrics.spread(positions, chosen))
        per_seed.append(metrics)
        arrays |= {f"seed{index}_{name}": value for name, value in branches.items()}
        if index == 0:
            pictures = draw(config, run, states, used, out_dir)
    return per_seed, arrays, pictures


def draw(config, run: AirCombatConfig, states: list[dict | None], used: np.ndarray, out_dir: Path) -> list[Path]:
    """3-D tracks and one Tacview file of the branches of the states with the most different outcomes."""
    from sims.aircombat import branches as branch_files

    num_options = len(OPTION_NAMES)
    kinds = {"options": (1, [f"a_d = {name}" for name in OPTION_NAMES], None)}
    if len(used):
        kinds = {"codes": (1 + num_options, [f"code {m}" for m in range(len(used))], used), **kinds}
    written = []
    for kind, (first, labels, chosen) in kinds.items():
        scored = []
        for index, state in enumerate(states):
            if state is None:
                continue
            rows = np.flatnonzero(state["mask"] if chosen is None else chosen)
            distinct = modes_metrics.distinct_outcomes(
                state[f"{kind.rstrip('s')}_end"][None], np.isin(np.arange(len(labels)), rows)[None]
            )[0]
            scored.append((-distinct, index, rows))
        for rank, (negative, index, rows) in enumerate(sorted(scored, key=lambda item: item[:2])[: config.pictures]):
            state = states[index]
            branches = [(labels[r], state["frames"][first + r]) for r in rows]
            title = (
                f"{run.name}: {kind} forced at step {state['time']} of test episode {index}, then "
                f"{config.steps} {config.policy}d steps: {-negative} different outcomes"
            )
            stem = out_dir / f"branches_{kind}_{rank}"
            written.append(branch_files.plot_branches(stem.with_suffix(".png"), branches, title=title))
            written.append(branch_files.write_branch_acmi(stem.with_suffix(".acmi"), branches, title=title))
    return written
