"""The air-combat test replays: a few test episodes of every seed's best checkpoint played again on a fresh test
pool that keeps those envs' step infos, checked against the test's and written as Tacview ACMI and a 3-D track PNG
(experiments.aircombat.training's docstring, "Replays")."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from experiments.aircombat.config import AirCombatConfig
from experiments.aircombat.session import HostSession, evaluate_seeds
from experiments.harness import reporting


def pick_replays(episodes: list[dict], count: int) -> list[int]:
    """Indices of up to `count` episodes: the first win and the first loss where both occur, then in order."""
    wins = [i for i, episode in enumerate(episodes) if episode["success"]]
    losses = [i for i, episode in enumerate(episodes) if not episode["success"]]
    picked = [group[0] for group in (wins, losses) if group][:count]
    return picked + [i for i in range(len(episodes)) if i not in picked][: count - len(picked)]


def same_episode(replayed: dict, tested: dict, rtol: float = 1e-5) -> bool:
    """The replay's episode dict equals the test episode's: every count and cause exactly, floats (the return)
    to `rtol` (its sum of 1800 step rewards rounds by batch size)."""
    if replayed.keys() != tested.keys():
        return False
    return all(
        np.isclose(a, b, rtol=rtol, atol=0.0) if isinstance(a, float) else a == b
        for a, b in ((replayed[k], tested[k]) for k in replayed)
    )


def write_replays(
    config: AirCombatConfig, session: HostSession, params, result: dict, make_test_env: Callable, directory: Path
) -> list:
    """Replays of the picked test episodes of every seed's best checkpoint (module docstring) -> their records."""
    from sims.aircombat.replay import EpisodeRecorder, plot_tracks, write_acmi

    if config.replays_per_seed == 0:
        return []
    episodes = config.test_episodes
    picks = {}  # env index of the test pool -> (seed, test episode)
    for seed in range(config.seeds):
        for index in pick_replays(result["episodes"][seed * episodes : (seed + 1) * episodes], config.replays_per_seed):
            picks[seed * episodes + index] = (seed, index)
    with make_test_env() as test_env:  # the test again, the picked envs' infos kept
        test_env.record(sorted(picks))
        evaluate_seeds(config, session, test_env, params, episodes)
        recordings = test_env.recordings
    directory.mkdir(parents=True, exist_ok=True)
    records = []
    for env_index, (seed, index) in sorted(picks.items()):
        recorder = EpisodeRecorder()
        for info in recordings[env_index]:  # the reset's info, then every step's up to the episode's end
            recorder.add(info)
            if "episode" in info:
                break
        episode, tested = recorder.episode, result["episodes"][env_index]
        outcome = "win" if episode["success"] else "loss"
        stem = f"seed{config.seed + seed}-test{index:03d}-{outcome}"
        title = f"{config.name} seed {config.seed + seed}, test episode {index}: {outcome} ({episode['end_cause']})"
        write_acmi(directory / f"{stem}.acmi", recorder.frames, title=title)
        plot_tracks(directory / f"{stem}.png", recorder.frames, title=title)
        records.append(
            {
                "seed": config.seed + seed,
                "test_episode": index,
                "file": stem,
                "episode": episode,
                "matches_test": same_episode(episode, tested),
            }
        )
    reporting.write_json({"replays": records}, directory / "replays.json")
    return [{key: record[key] for key in ("seed", "test_episode", "file", "matches_test")} for record in records]
