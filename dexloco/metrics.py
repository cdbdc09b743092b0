"""Evaluation metrics and the paper's reference numbers.

Success: the trunk comes within ``termination.goal_distance`` (d_g) of the global goal before
the time limit. Collision count of a trial: the sum over its policy steps of the number of
non-foot bodies (trunk, hips, thighs, calves) touching the terrain; reported as the mean over
successful trials. The per-level figures of a benchmark's trials: :func:`summarise`.
Convergence: see :func:`convergence_steps`; spread: :func:`terrain_se`, and of two checkpoints'
difference on the same trials: :func:`paired_difference`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from dexloco import robot

APPROACHES = {"confined_e2e": "end-to-end dexterity", "confined_hier": "hierarchical dexterity",
              "confined_param": "parameterised motor skills"}

# Xu, Raj, Xiao & Stone (2024): success rate (%) and mean collisions over successful trials.
PAPER = {
    "confined_e2e": {"success": {"easy": 29.4, "medium": 7.0, "hard": 5.1},
                     "collisions": {"easy": 7.9, "medium": 16.2, "hard": 29.8}, "convergence_steps": 600e6},
    "confined_hier": {"success": {"easy": 96.8, "medium": 51.5, "hard": 39.4},
                      "collisions": {"easy": 3.8, "medium": 32.3, "hard": 43.6}, "convergence_steps": 40e6},
    "confined_param": {"success": {"easy": 65.7, "medium": 4.0, "hard": 2.4},
                       "collisions": None, "convergence_steps": 80e6},
}

# Our collision count split by body group (per policy step, summed over the trial), and the
# count nearest the authors' (trunk, thighs and calves, no hips): contacts that begin, so a calf
# resting on a pyramid for a second counts once rather than 50 times.
COLLISION_GROUPS = {"trunk": robot.part_columns((robot.TRUNK,)), "hips": robot.part_columns(robot.HIPS),
                    "thighs": robot.part_columns(robot.THIGHS), "calves": robot.part_columns(robot.CALVES)}
AUTHORS_COLUMNS = robot.part_columns((robot.TRUNK, *robot.THIGHS, *robot.CALVES))


def summarise(trials: dict[str, np.ndarray], trials_per_terrain: int = 1) -> dict:
    """Per-level figures of terrain-major per-trial arrays, with standard errors (terrain_se)."""
    out = {}
    terrain_of = np.arange(len(trials["level"])) // trials_per_terrain
    for level in dict.fromkeys(trials["level"].tolist()):
        sel = trials["level"] == level
        ok = sel & trials["success"]
        # every episode ends on the goal, a fall or the time limit: what is neither timed out
        timed_out = sel & ~trials["success"] & ~trials["fell"]
        terrain = np.unique(terrain_of[sel], return_inverse=True)[1]

        def per_terrain(values: np.ndarray) -> np.ndarray:
            return np.bincount(terrain, weights=values[sel].astype(float))

        tried, won = per_terrain(np.ones(len(sel))), per_terrain(trials["success"])
        scraped = per_terrain(trials["collisions"] * trials["success"])
        begun = per_terrain(trials["collision_onsets"] * trials["success"])
        out[level] = {"success_rate": float(trials["success"][sel].mean()), "trials": int(sel.sum()),
                      "successes": int(ok.sum()),
                      "mean_collisions": float(trials["collisions"][ok].mean()) if ok.any() else None,
                      "mean_collisions_by_group": ({g: float(trials["collisions_by_group"][ok, k].mean())
                                                    for k, g in enumerate(COLLISION_GROUPS)} if ok.any() else None),
                      "mean_collision_onsets": float(trials["collision_onsets"][ok].mean()) if ok.any() else None,
                      "mean_time_s": float(trials["time_s"][ok].mean()) if ok.any() else None,
                      "mean_progress_m": float(trials["progress_m"][sel].mean()),
                      "fall_rate": float(trials["fell"][sel].mean()),
                      "timeout_rate": float(timed_out.sum() / sel.sum()),
                      # how far the robots that ran out of time got: stuck at the first pyramids, or nearly there
                      "mean_progress_timed_out_m": float(trials["progress_m"][timed_out].mean()) if timed_out.any() else None,
                      "terrains": len(tried),
                      # per-terrain sums, in terrain order: two checkpoints on the same trials can be
                      # compared terrain by terrain (terrain_se of the paired difference)
                      "per_terrain": {"trials": tried.astype(int).tolist(), "successes": won.astype(int).tolist(),
                                      "falls": per_terrain(trials["fell"]).astype(int).tolist(),
                                      "collisions": scraped.tolist(), "collision_onsets": begun.tolist()},
                      "success_rate_se": terrain_se(won, tried),
                      "mean_collisions_se": terrain_se(scraped, won),
                      "mean_collision_onsets_se": terrain_se(begun, won)}
    return out


def convergence_steps(env_steps: np.ndarray, success: np.ndarray, window: int = 20,
                      fraction: float = 0.95, final: int = 50) -> float | None:
    """Env steps until the success rate has settled.

    The per-iteration success rate is smoothed with a trailing running mean over ``window``
    iterations; its final level is the mean of the smoothed rate over the last ``final``
    iterations. Training has converged at the first iteration from which the smoothed rate stays
    at or above ``fraction`` of that level to the end. Staying, not first touching: an early
    spike must not count. Rows whose rate is NaN (a run's warm-up, see :func:`read_progress`)
    are left out.
    None if the run never succeeded, or had not settled by its last iteration.
    """
    env_steps = np.asarray(env_steps, dtype=float)
    success = np.asarray(success, dtype=float)
    measured = ~np.isnan(success)
    env_steps, success = env_steps[measured], success[measured]
    if len(success) == 0:
        return None
    smooth = trailing_mean(success, window)
    level = smooth[-final:].mean()
    if level <= 0:
        return None
    below = np.flatnonzero(smooth < fraction * level)
    if len(below) == 0:
        return float(env_steps[0])
    if below[-1] == len(success) - 1:
        return None
    return float(env_steps[below[-1] + 1])


def trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Each entry's mean with up to ``window - 1`` entries before it (fewer at the start)."""
    kernel = np.ones(min(window, len(values)))
    return np.convolve(values, kernel, mode="full")[: len(values)] / np.minimum(
        np.arange(1, len(values) + 1), len(kernel))


def segment_starts(wall_s: np.ndarray) -> np.ndarray:
    """The rows of a progress.csv where each run segment begins: the first, and each resume's,
    whose wall_s starts again below the row before."""
    return np.concatenate([[0], np.flatnonzero(np.diff(wall_s) < 0) + 1])


def read_progress(path: Path, warmup: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """(env_steps, success_rate) columns of a train.py progress.csv, or None if absent/empty.

    The success rate of the first ``warmup`` iterations of every run in the file (the first
    one's, and each resume's: its wall_s starts again below the row before) reads NaN. A run
    resets every env at once, so until one episode length has passed only the short episodes
    have finished, the falls and the quick successes, and the rate reads low or high whatever
    the policy; counted, those rows would look like a dip or a spike right after each resume.
    """
    if not path.is_file():
        return None
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    env_steps = np.array([float(r["env_steps"]) for r in rows])
    success = np.array([float(r["success_rate"]) for r in rows])
    wall = np.array([float(r["wall_s"]) for r in rows])
    for start in segment_starts(wall):
        success[start:start + warmup] = np.nan
    return env_steps, success


def terrain_se(totals: np.ndarray, counts: np.ndarray, draws: int = 2000) -> float | None:
    """Standard error of sum(totals) / sum(counts), per-terrain sums, by resampling whole terrains.

    The trials of one terrain share its pyramids and are not independent: with 10 trials on each
    of 100 terrains the spread lies between that of 1000 draws and of 100, the nearer 100 the
    more the terrain decides the outcome. None below two terrains with a count.
    """
    if np.count_nonzero(counts) < 2:
        return None
    pick = _terrain_draws(len(counts), draws)
    num, den = totals[pick].sum(1), counts[pick].sum(1)
    return float(np.std(num[den > 0] / den[den > 0], ddof=1))


def paired_difference(base: tuple[np.ndarray, np.ndarray], new: tuple[np.ndarray, np.ndarray],
                      draws: int = 2000) -> tuple[float | None, float | None]:
    """``new``'s sum(totals) / sum(counts) less ``base``'s, per-terrain sums of the same terrains, and its
    standard error from resampling whole terrains, the same draws for both.

    Two checkpoints on the same trials meet the same pyramids, so what a terrain makes hard cancels
    in the difference: its spread is far below that of either ratio alone (terrain_se). The
    difference is None where either has no count at all, its error None below two terrains.
    """
    (base_totals, base_counts), (new_totals, new_counts) = base, new
    if len(base_counts) != len(new_counts):
        raise ValueError(f"per-terrain sums over {len(base_counts)} and {len(new_counts)} terrains do not pair")
    if base_counts.sum() == 0 or new_counts.sum() == 0:
        return None, None
    diff = float(new_totals.sum() / new_counts.sum() - base_totals.sum() / base_counts.sum())
    if min(np.count_nonzero(base_counts), np.count_nonzero(new_counts)) < 2:
        return diff, None
    pick = _terrain_draws(len(base_counts), draws)
    base_den, new_den = base_counts[pick].sum(1), new_counts[pick].sum(1)
    both = (base_den > 0) & (new_den > 0)
    drawn = new_totals[pick].sum(1)[both] / new_den[both] - base_totals[pick].sum(1)[both] / base_den[both]
    return diff, float(np.std(drawn, ddof=1))


def _terrain_draws(num_terrains: int, draws: int) -> np.ndarray:
    """Indices of ``draws`` resamplings of the terrains, with replacement; fixed, so reruns agree."""
    return np.random.default_rng(0).integers(0, num_terrains, (draws, num_terrains))
