"""The air-combat references: ownships that learn nothing, on each scenario's test episodes (evaluation pool 1, the
seeds a trained run's test evaluation plays, `experiments.aircombat.TEST_POOL`).

- `random`: a_d uniform over the options valid at that step, a_c uniform on [0, 1]^4 (a policy before training);
- `noop`: NoOp and a neutral stick (an aircraft that does nothing);
- `missile-when-valid`: Missile whenever the lock allows it, neutral stick (what firing alone wins);
- `pursuer`: the scripted Hard pursuer's pilot in the ownship's seat (sims/aircombat/opponents.py);
- `expert`: the strongest scripted ownship of the project's own pieces (opponents.EXPERT: lead pursuit that keeps
  the lock, a two-missile ripple inside 6 km, the gun, countermeasures, beaming, ground and collision avoidance).

The calibration targets (issue 30, 64 test episodes each): random <= 10 % on every scenario, noop 0 %, expert >= 90 %
on Easy, 40-75 % on Medium, 20-60 % on Hard, Easy > Medium > Hard.
"""

from __future__ import annotations

import collections

import numpy as np

from experiments.harness.reporting import wilson
from sims.aircombat import duels, scenarios
from sims.aircombat.host_env import evaluation_seed

AIRCOMBAT_REFERENCES = (duels.RANDOM_PILOT, duels.NOOP_PILOT, duels.MISSILE_WHEN_VALID, "pursuer", "expert")
AIRCOMBAT_SCENARIOS = ("easy", "medium", "hard", "hard-learned")
TEST_POOL = 1  # experiments.aircombat.session.TEST_POOL (not imported: that pulls in JAX)


def known_scenarios() -> tuple[str, ...]:
    return tuple(scenarios.SCENARIOS)


def test_seeds(episodes: int) -> list[int]:
    """The seeds of the first `episodes` test episodes (env i of the test pool is reset with the pool's seed + i)."""
    first = evaluation_seed(TEST_POOL)
    return [first + i for i in range(episodes)]


def summarize(episodes: list[dict]) -> dict:
    """Success (with its Wilson 95 % interval), TTE, SPE, shots, countermeasures and end causes of some episodes."""
    n = len(episodes)
    wins = sum(bool(e["success"]) for e in episodes)

    def mean(key: str) -> float:
        return float(np.mean([e[key] for e in episodes]))

    return {
        "episodes": n,
        "success": wins / n,
        "success_ci95": list(wilson(wins, n)),
        "tte": mean("tte"),
        "spe": mean("spe"),
        "missiles_fired": mean("missiles_fired"),
        "missiles_hit": mean("missiles_hit"),
        "gun_kills": mean("gun_kills"),
        "countermeasures_used": mean("countermeasures_used"),
        "countermeasures_effective": mean("countermeasures_effective"),
        "opponent_missiles_fired": mean("opponent_missiles_fired"),
        "length": mean("length"),
        "end_causes": dict(collections.Counter(e["end_cause"] for e in episodes).most_common()),
    }


def measure_aircombat(
    scenario_names=AIRCOMBAT_SCENARIOS, references=AIRCOMBAT_REFERENCES, episodes: int = 64, workers: int | None = None
) -> dict:
    """{scenario: {reference: summary}} over the first `episodes` test episodes (`workers` spawned processes; 0
    in-process). Each episode is seeded by its own seed, so the numbers do not depend on `workers`."""
    unknown = [name for name in references if name not in AIRCOMBAT_REFERENCES]
    if unknown:
        raise ValueError(f"unknown air-combat reference {unknown[0]!r}: use some of {list(AIRCOMBAT_REFERENCES)}")
    seeds = test_seeds(episodes)
    table = {}
    for name in scenario_names:
        scenario = scenarios.get_scenario(name)
        table[name] = {ref: summarize(duels.fly_many(scenario, ref, seeds, workers)) for ref in references}
    return table


COLUMNS = (
    ("success", lambda s: f"{s['success']:.3f}"),
    ("95% CI", lambda s: "[{:.2f}, {:.2f}]".format(*s["success_ci95"])),
    ("TTE", lambda s: f"{s['tte']:.0f}"),
    ("SPE", lambda s: f"{s['spe']:.2f}"),
    ("fired", lambda s: f"{s['missiles_fired']:.2f}"),
    ("hits", lambda s: f"{s['missiles_hit']:.2f}"),
    ("gun", lambda s: f"{s['gun_kills']:.2f}"),
    ("CMs", lambda s: f"{s['countermeasures_used']:.2f}"),
    ("opp fired", lambda s: f"{s['opponent_missiles_fired']:.2f}"),
)


def format_table(table: dict) -> str:
    """One block per scenario: a row per reference, then its end causes."""
    lines = []
    for scenario, rows in table.items():
        n = next(iter(rows.values()))["episodes"]
        lines.append(f"{scenario} ({n} test episodes)")
        header = f"  {'reference':<20}" + "".join(f"{name:>14}" for name, _ in COLUMNS) + "  end causes"
        lines.append(header)
        for ref, s in rows.items():
            causes = ", ".join(f"{cause} {count}" for cause, count in s["end_causes"].items())
            lines.append(f"  {ref:<20}" + "".join(f"{cell(s):>14}" for _, cell in COLUMNS) + f"  {causes}")
    return "\n".join(lines)
