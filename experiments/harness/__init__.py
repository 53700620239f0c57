"""What every experiment shares, below the experiments themselves (experiments.maze, experiments.aircombat) and the
tools over them (experiments.sweep, experiments.modes, experiments.opponent):

- base_config: `RunConfig`, the fields every experiment config has;
- config_layers: the algorithm names, the layering of defaults / preset / algorithm / given values, the checks,
  the run-directory guard and the preset-first command line;
- chunk_loop: the host loop of chunks, validations and checkpoints;
- checkpointing: orbax checkpoints between chunks;
- progress: a run's history (curves, validations, the best checkpoint) and its checkpoint;
- outputs: the run directory and the files every run writes;
- reporting: statistics across seeds, atomic JSON / CSV / NPZ writes and the plots;
- seeds: the seeds' keys and their spread over the devices.
"""
