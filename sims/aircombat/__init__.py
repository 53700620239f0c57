"""JSBSim F-16 1v1 air combat (paper Sec. IV-B): `AirCombatEnv`, registered as "tart/AirCombat-v0".

Importing this package does not import JSBSim or JAX; the FDMs are built when an env is created.
"""

import gymnasium as gym

from sims.aircombat.env import AirCombatEnv
from sims.aircombat.scenarios import CURRICULUM, SCENARIOS, ScenarioConfig, curriculum_stage, get_scenario

ENV_ID = "tart/AirCombat-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sims.aircombat.env:AirCombatEnv")

__all__ = ["AirCombatEnv", "CURRICULUM", "ENV_ID", "SCENARIOS", "ScenarioConfig", "curriculum_stage", "get_scenario"]
