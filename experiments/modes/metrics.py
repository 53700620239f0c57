"""The numbers of experiments.modes, from its branches' rollouts (host side, numpy).

Every function takes one seed's arrays with the states on the first axis. Definitions (the paper names the two
properties, Sec. V-C / Fig. 1, but gives no measure; these are ours):

- **action spread across codes** at a state: sqrt(mean over a_c's dimensions of the variance over codes of the
  a_c that pi_c(. | s, a_d, c_m) gives at the branch step, greedy (its squashed mean)), a_d the policy's own;
- **sampling spread**: the same statistic over a_c resampled from pi_c(. | s, a_d, q) with the policy's own code;
- **multi-modality index** = mean across-code spread / mean sampling spread: above 1, choosing another code moves
  a_c further than pi_c's own noise does; near 0, the codes do not change the action;
- **outcome share**: the share of states where at least two branches (codes, or allowed options) stand in
  different cells after the rollout; its **floor** is the share where two rollouts of the sampled policy, nothing
  forced, end apart (what chance alone separates);
- **causal-dependency gap**: the mean over pairs of branches of the mean L2 distance between their a_c over the
  first K steps (both episodes still running), for option branches; the same for code branches and for two
  sampled unforced rollouts (the resampling distance) gives its scale.
"""

from __future__ import annotations

import itertools

import numpy as np


def spread(actions: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """sqrt(mean_d var over the chosen rows): actions (N, R, D), chosen (N, R) bool -> (N,) (NaN below 2 rows)."""
    count = chosen.sum(axis=1)
    weights = chosen[..., None].astype(np.float64)
    mean = (actions * weights).sum(axis=1) / np.maximum(count, 1)[:, None]
    variance = (((actions - mean[:, None]) ** 2) * weights).sum(axis=1) / np.maximum(count, 1)[:, None]
    return np.where(count >= 2, np.sqrt(variance.mean(axis=-1)), np.nan)


def distinct_outcomes(end_cells: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Distinct end cells among the chosen branches: end_cells (N, R, 2), chosen (N, R) -> (N,) int (0: none)."""
    return np.array([len({tuple(cell) for cell in cells[rows]}) for cells, rows in zip(end_cells, chosen, strict=True)])


def pairwise_action_distance(actions: np.ndarray, alive: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Mean over pairs of chosen branches of the mean L2 distance of their a_c at the steps both are alive.

    actions (N, R, K, D), alive (N, R, K) bool, chosen (N, R) -> (N,) (NaN where no pair has a common step).
    """
    result = np.full(actions.shape[0], np.nan)
    for n in range(actions.shape[0]):
        distances = []
        for a, b in itertools.combinations(np.flatnonzero(chosen[n]), 2):
            both = alive[n, a] & alive[n, b]
            if both.any():
                distances.append(np.linalg.norm(actions[n, a, both] - actions[n, b, both], axis=-1).mean())
        if distances:
            result[n] = float(np.mean(distances))
    return result


def nanmean(values: np.ndarray) -> float:
    """The mean of the finite values (NaN when there is none)."""
    values = np.asarray(values, np.float64)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def seed_metrics(branches: dict, used_codes: np.ndarray) -> dict:
    """One seed's numbers (module docstring) from `experiments.modes.branch_seed`'s arrays.

    branches: "valid" (N,) states used; "mask" (N, A) options allowed there; "option_actions" (N, A, K, D),
    "option_alive" (N, A, K), "option_end" (N, A, 2); "code_*" the same over the M codes (absent without VQ);
    "samples" (N, S, D) resampled a_c; "floor_actions" (N, 2, K, D), "floor_alive" (N, 2, K), "floor_end" (N, 2, 2).
    used_codes (M,) bool: the codes the policy chose itself along its unforced branches.
    """
    valid = branches["valid"]
    mask = branches["mask"][valid]
    two_options = mask.sum(axis=1) >= 2
    metrics = {"states": int(valid.sum()), "states_with_two_options": int(two_options.sum())}
    options = {
        "outcome_share_options": distinct_outcomes(branches["option_end"][valid], mask) >= 2,
        "causal_gap_options": pairwise_action_distance(
            branches["option_actions"][valid], branches["option_alive"][valid], mask
        ),
    }
    metrics |= {name: nanmean(np.where(two_options, value, np.nan)) for name, value in options.items()}
    floor_chosen = np.ones((int(valid.sum()), 2), bool)
    metrics["outcome_share_floor"] = nanmean(distinct_outcomes(branches["floor_end"][valid], floor_chosen) >= 2)
    metrics["resampling_distance"] = nanmean(
        pairwise_action_distance(branches["floor_actions"][valid], branches["floor_alive"][valid], floor_chosen)
    )
    metrics["sampling_spread"] = nanmean(
        spread(branches["samples"][valid], np.ones(branches["samples"].shape[:2], bool)[valid])
    )
    if "code_actions" not in branches:
        return metrics
    first = branches["code_actions"][valid][:, :, 0]  # (N, M, D): a_c at the branch step
    for suffix, codes in (("", used_codes), ("_all_codes", np.ones_like(used_codes))):
        chosen = np.broadcast_to(codes, first.shape[:2])
        metrics[f"action_spread_codes{suffix}"] = nanmean(spread(first, chosen))
        metrics[f"multimodality_index{suffix}"] = metrics[f"action_spread_codes{suffix}"] / metrics["sampling_spread"]
        distinct = distinct_outcomes(branches["code_end"][valid], chosen)
        metrics[f"outcome_share_codes{suffix}"] = nanmean(distinct >= 2)
        metrics[f"distinct_cells_codes{suffix}"] = nanmean(distinct)
    chosen = np.broadcast_to(used_codes, first.shape[:2])
    metrics["causal_gap_codes"] = nanmean(
        pairwise_action_distance(branches["code_actions"][valid], branches["code_alive"][valid], chosen)
    )
    metrics["codes_used"] = int(used_codes.sum())
    return metrics
