"""References that learn nothing, flown on every scenario's test episodes: the floor and the ceiling that a learner's
Table I row is read against (issue 30: a benchmark is calibrated against these, never against a learner).

    python -m experiments.references --domain aircombat   # random, noop, missile-when-valid, pursuer, expert
    python -m experiments.references --domain maze        # random, the waypoint follower, the option oracle

Each prints one table per scenario and writes `references_<domain>.json` (atomically) to `--out-dir`. The
domains are separate modules (`aircombat`, no JAX; `maze`, JAX) imported by the command as needed.
"""
