"""Air-combat demo: one episode of a scripted ownship (or a do-nothing one) against a scenario's opponent,
written as a Tacview replay and a 3-D track picture.

    python -m experiments.aircombat_demo --scenario medium --ownship pursuer --seed 0

Writes `replay.acmi` (open it in Tacview), `tracks.png` and `episode.json` (the episode's metrics and the
event log) to `out_dir`. The ownship flies our own scripted pilots (`sims.aircombat.opponents`): "pursuer"
(Hard's armed lead pursuit), "reactive" (Medium's), "evader" (Easy's, unarmed) or "none" (NoOp, neutral stick).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from experiments.harness import config_layers
from sims.aircombat.env import AirCombatEnv, action_from_controls
from sims.aircombat.opponents import PILOTS, ScriptedPilot
from sims.aircombat.replay import EpisodeRecorder, plot_tracks, write_acmi


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    scenario: Literal["easy", "medium", "hard", "hard-scripted"] = "medium"  # paper Sec. IV-B.3
    ownship: Literal["pursuer", "reactive", "evader", "none"] = "pursuer"  # who flies the ownship
    seed: int = 0  # the episode's seed (start geometry)
    out_dir: Path = Path("runs/aircombat_demo")


def run(config: DemoConfig) -> dict:
    """Fly one episode, write the replay files, return the episode's metrics."""
    config_layers.check_output_dir(config.out_dir)  # before the episode is flown, not after
    config_layers.check_seed(config.seed)
    env = AirCombatEnv(config.scenario)
    pilot = None if config.ownship == "none" else ScriptedPilot(PILOTS[config.ownship])
    recorder, events = EpisodeRecorder(), []
    _, info = env.reset(seed=config.seed)
    if pilot is not None:
        pilot.reset(np.random.default_rng(config.seed))
    recorder.add(info)
    while True:
        if pilot is None:
            action = (0, np.full(4, 0.5, np.float32))
        else:
            option, controls = pilot.act(env.pilot_view())
            action = (option, action_from_controls(controls))
        _, _, terminated, truncated, info = env.step(action)
        recorder.add(info)
        events += [f"t={info['time_s']:.1f}s {event}" for event in info["events"]]
        if terminated or truncated:
            break
    config.out_dir.mkdir(parents=True, exist_ok=True)
    title = f"{config.scenario}: {config.ownship} ownship vs {env.scenario.opponent_name}, seed {config.seed}"
    write_acmi(config.out_dir / "replay.acmi", recorder.frames, title=title)
    plot_tracks(config.out_dir / "tracks.png", recorder.frames, title=title)
    summary = {
        "config": {k: str(v) for k, v in dataclasses.asdict(config).items()},
        "episode": info["episode"],
        "events": events,
    }
    tmp = config.out_dir / "episode.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, config.out_dir / "episode.json")
    return info["episode"]


def main(argv: list[str] | None = None) -> dict:
    """The command line; a bad --out-dir or --seed exits 2 naming it."""

    def run_and_report(config: DemoConfig) -> dict:
        episode = run(config)
        print(json.dumps(episode, indent=2))
        print(f"wrote {config.out_dir}/replay.acmi, tracks.png, episode.json")
        return episode

    return config_layers.run_cli("experiments.aircombat_demo", run_and_report, lambda: tyro.cli(DemoConfig, args=argv))


if __name__ == "__main__":
    main()
