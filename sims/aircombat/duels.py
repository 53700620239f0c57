"""Duels: a pilot in the ownship's seat against a scenario's opponent, over fixed seeds, to measure an opponent.

The ownship is flown by a named pilot: "noop" (NoOp, neutral stick: an aircraft that does nothing), "random" (a_d
uniform over the options valid at that step, a_c uniform on [0, 1]^4, from a generator seeded by the episode's
seed), "missile-when-valid" (Missile whenever the mask allows it, else NoOp; neutral stick), a scripted pilot's
name (`opponents.PILOTS`, on `env.pilot_view()`), or a learned pilot's .npz (`learned_pilot`, on the ownship's
own observation). The first three and the scripted "pursuer" and "expert" are experiments.references' ownships
that learn nothing. The opponent is whatever the scenario flies. Outcomes are counted from the
opponent's side (`outcome`). Episodes run in-process, spread over spawned worker processes that import numpy,
jsbsim and this package only (no JAX), each episode seeded by its own seed: the results do not depend on how
many workers there are.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from collections.abc import Callable

import numpy as np

from sims.aircombat.autopilot import action_from_controls
from sims.aircombat.env import AirCombatEnv
from sims.aircombat.opponents import pilot_for
from sims.aircombat.replay import record_episode
from sims.aircombat.weapons import MISSILE, NOOP

NOOP_PILOT, RANDOM_PILOT, MISSILE_WHEN_VALID = "noop", "random", "missile-when-valid"
NEUTRAL = np.array([0.5, 0.5, 0.5, 0.5], np.float32)  # a_c of a centred stick at military power
OPPONENT_WINS = ("shot_down_missile", "shot_down_gun", "crashed_floor", "crashed_overload", "crashed_nonfinite")
OWNSHIP_WINS = ("opponent_shot_down_missile", "opponent_shot_down_gun", "opponent_crashed")


def outcome(episode: dict) -> str:
    """The opponent's result: "win" (the ownship was lost, the opponent flies on), "loss" (the ownship won) or
    "draw" (timeout, collision, mutual loss)."""
    cause = episode["end_cause"]
    return "win" if cause in OPPONENT_WINS else "loss" if cause in OWNSHIP_WINS else "draw"


def ownship_policy(env: AirCombatEnv, pilot: str, seed: int) -> Callable:
    """policy(obs, info) -> action of the named ownship pilot (module docstring) on `env`."""
    if pilot == NOOP_PILOT:
        return lambda obs, info: (0, NEUTRAL)
    if pilot == MISSILE_WHEN_VALID:
        return lambda obs, info: (MISSILE if info["action_mask"][MISSILE] else NOOP, NEUTRAL)
    if pilot == RANDOM_PILOT:
        rng = np.random.default_rng(seed)

        def random_policy(obs, info):
            return int(rng.choice(np.flatnonzero(info["action_mask"]))), rng.uniform(0.0, 1.0, 4).astype(np.float32)

        return random_policy
    flier = pilot_for(pilot)
    flier.reset(np.random.default_rng(seed))

    def policy(obs, info):
        option, controls = flier.act(env.pilot_view(observe=flier.observes))
        return option, action_from_controls(controls)

    return policy


def fly(scenario, pilot: str, seed: int, record: bool = False) -> dict:
    """One episode of `pilot` against `scenario`'s opponent from `seed`: its `info["episode"]`, with "frames"
    (replay.EpisodeRecorder's) when `record`."""
    env = AirCombatEnv(scenario)
    frames, episode = record_episode(env, ownship_policy(env, pilot, seed), seed)
    if episode is None:
        raise RuntimeError(f"the duel of {pilot!r} from seed {seed} did not end")
    return {**episode, "frames": frames} if record else episode


def fly_many(scenario, pilot: str, seeds, workers: int | None = None) -> list[dict]:
    """`fly` for every seed (in order), in `workers` spawned processes (None: one per core; 0: in-process)."""
    seeds = [int(seed) for seed in seeds]
    workers = min(len(os.sched_getaffinity(0)), len(seeds)) if workers is None else workers
    if workers == 0:
        return [fly(scenario, pilot, seed) for seed in seeds]
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as executor:
        return list(executor.map(fly, [scenario] * len(seeds), [pilot] * len(seeds), seeds))


def tally(episodes: list[dict]) -> dict:
    """Counts of the opponent's wins (by kill and by the ownship's crash), losses and draws, and the win rate."""
    outcomes = [outcome(episode) for episode in episodes]
    crashes = sum(episode["end_cause"].startswith("crashed") for episode in episodes)
    n = len(episodes)
    return {
        "episodes": n,
        "wins": outcomes.count("win"),
        "wins_by_kill": outcomes.count("win") - crashes,
        "wins_by_crash": crashes,
        "losses": outcomes.count("loss"),
        "draws": outcomes.count("draw"),
        "win_rate": outcomes.count("win") / n if n else float("nan"),
        "opponent_missiles_fired": float(np.mean([e["opponent_missiles_fired"] for e in episodes])) if n else 0.0,
    }
