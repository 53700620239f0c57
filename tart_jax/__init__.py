"""TART: the trainer (networks, losses, PPO and the baselines)."""
