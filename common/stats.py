"""Statistics for the closed-loop evaluation: binomial intervals, paired tests, and the
distillation effect pooled over seeds with layouts as the unit.

The design they serve (evaluate.py): every policy drives the same episodes; each held-out episode
is its own layout; each training seed re-trains the policies and drives the same episodes again.
So a comparison of two policies is a matrix of paired outcomes

    diff[s, l] = success_A[s, l] - success_B[s, l]  in {-1, 0, 1},  s = seed, l = layout,

with two crossed random factors: layouts (a new layout sample would change every row) and seeds
(a new training run would change every column). The effect is the mean of diff (points of success
rate). Its interval comes from the pigeonhole bootstrap (Owen 2007, "The pigeonhole bootstrap"),
which resamples seeds and layouts independently, with replacement, and keeps every (seed, layout)
cell of the draw; resampling episodes as if independent would overstate the evidence. With few
seeds it is conservative: on simulated data with 3 seeds its standard error is about 1.4x the
estimate's true spread (tests/test_stats.py measures it), so the intervals err on the wide side. The test is a
paired permutation test at the layout level: under "no difference", the two policies' labels can
be swapped within a layout (for all its seeds at once), i.e. each layout's mean difference changes
sign. Exact enumeration where the layouts that differ are few, Monte Carlo otherwise.

Held-out appearances add a level (README: Evaluation protocol). The claim there is about a new
look drawn from the procedural generator, so the look is the unit: many looks, a few layouts each,
and a matrix diff[s, g, l] (seed, look, layout within the look). `look_bootstrap` resamples seeds
and looks independently (crossed, as above), each drawn look with all of its layouts; resampling
the layouts again inside each drawn look (the two-stage bootstrap) counts the layout-to-layout
variance twice (Davison and Hinkley 1997, section 3.8; Field and Welsh 2007): a drawn look's mean
already carries it. Both are here (`resample_layouts`), and tests/test_stats.py measures each one's
coverage with a look-level random effect; the rule that chose the default is in
docs/experiments/unit_of_appearance.md. The permutation test flips the sign of each look's mean
difference: under "no effect on average over looks", a look is as likely to favour either policy.
"""
from __future__ import annotations

import itertools
import math

import numpy as np

Z95 = 1.959963984540054  # two-sided 95% normal quantile
Z80 = 0.8416212335729143  # one-sided 80% quantile (power)
EXACT_MAX_LAYOUTS = 18  # enumerate 2^k sign patterns up to this many non-zero layouts


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (95% for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def sign_test(only_a: int, only_b: int) -> float:
    """Exact two-sided sign test on the discordant pairs (McNemar's exact test)."""
    k, m = min(only_a, only_b), only_a + only_b
    return min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2 ** m) if m else 1.0


def pigeonhole_bootstrap(diff: np.ndarray, draws: int = 4000, seed: int = 0) -> np.ndarray:
    """Bootstrap means of diff (S, L): seeds and layouts resampled independently -> (draws,)."""
    diff = np.asarray(diff, dtype=np.float64)
    s, l = diff.shape
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    for start in range(0, draws, 500):  # chunks keep memory at 500 x S x L
        n = min(500, draws - start)
        rows = rng.integers(0, s, (n, s))  # (n, S)
        cols = rng.integers(0, l, (n, l))  # (n, L)
        out[start:start + n] = diff[rows[:, :, None], cols[:, None, :]].mean(axis=(1, 2))
    return out


def layout_permutation_p(diff: np.ndarray, draws: int = 20000, seed: int = 0) -> float:
    """Two-sided paired permutation test at the layout level on diff (S, L): the p-value of the mean
    difference under random sign flips of each layout's mean over seeds."""
    return sign_flip_p(np.asarray(diff, dtype=np.float64).mean(axis=0), draws, seed)


def sign_flip_p(unit_means: np.ndarray, draws: int = 20000, seed: int = 0) -> float:
    """Two-sided sign-flip test of mean(unit_means) = 0, unit_means (U,) one mean difference per unit
    the design randomises (a layout, or a look): exact below EXACT_MAX_LAYOUTS units that differ."""
    per_layout = np.asarray(unit_means, dtype=np.float64)  # (U,)
    observed = abs(per_layout.mean())
    nonzero = per_layout[np.abs(per_layout) > 1e-12]  # units with no difference cannot move the statistic
    if len(nonzero) == 0:
        return 1.0
    total = len(per_layout)
    tolerance = 1e-9 * max(1.0, observed)
    if len(nonzero) <= EXACT_MAX_LAYOUTS:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(nonzero))))  # (2^k, k)
        stats = np.abs(signs @ nonzero) / total
        return float(np.mean(stats >= observed - tolerance))
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, draws, 5000):
        n = min(5000, draws - start)
        signs = rng.choice((1.0, -1.0), size=(n, len(nonzero)))
        hits += int(np.sum(np.abs(signs @ nonzero) / total >= observed - tolerance))
    return (1 + hits) / (1 + draws)  # the observed labelling counts as one of the permutations


def paired_effect(diff: np.ndarray, draws: int = 4000, seed: int = 0) -> dict:
    """The mean paired difference of diff (S, L) in points, its 95% pigeonhole-bootstrap interval,
    the layout-level permutation p-value, and the smallest effect this design could detect
    (two-sided 5%, power 80%: (z_0.975 + z_0.8) x the bootstrap standard error)."""
    diff = np.asarray(diff, dtype=np.float64)
    if diff.ndim != 2 or diff.shape[1] < 2:
        raise ValueError(f"a paired effect needs a (seeds, layouts) matrix with >= 2 layouts, got shape {diff.shape}")
    boot = pigeonhole_bootstrap(diff, draws, seed)
    se = float(boot.std(ddof=1))
    return {"effect_pts": 100 * float(diff.mean()),
            "ci95": [100 * float(np.quantile(boot, 0.025)), 100 * float(np.quantile(boot, 0.975))],
            "p_value": layout_permutation_p(diff, seed=seed), "standard_error_pts": 100 * se,
            "min_detectable_effect_pts": 100 * (Z95 + Z80) * se,
            "discordant_fraction": float(np.mean(diff != 0)),
            "episodes": int(diff.size), "layouts": int(diff.shape[1]), "seeds": int(diff.shape[0])}


def look_bootstrap(diff: np.ndarray, draws: int = 4000, seed: int = 0, resample_layouts: bool = False) -> np.ndarray:
    """Bootstrap means of diff (S, G, L) = (seeds, looks, layouts within a look) -> (draws,): seeds and
    looks resampled independently with replacement, each drawn look with all its layouts, or with its
    layouts resampled again (resample_layouts: the two-stage bootstrap, which counts them twice)."""
    diff = np.asarray(diff, dtype=np.float64)
    s, g, l = diff.shape
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    chunk = max(1, 2_000_000 // diff.size)  # chunks keep memory at about 2e6 cells
    for start in range(0, draws, chunk):
        n = min(chunk, draws - start)
        rows = rng.integers(0, s, (n, s))  # (n, S)
        looks = rng.integers(0, g, (n, g))  # (n, G)
        layouts = rng.integers(0, l, (n, g, l)) if resample_layouts else np.broadcast_to(np.arange(l), (n, g, l))
        cells = diff[rows[:, :, None, None], looks[:, None, :, None], layouts[:, None, :, :]]  # (n, S, G, L)
        out[start:start + n] = cells.mean(axis=(1, 2, 3))
    return out


def look_effect(diff: np.ndarray, draws: int = 4000, seed: int = 0, resample_layouts: bool = False) -> dict:
    """paired_effect's fields for diff (S, G, L) with the look as the unit: the mean paired difference
    in points, its 95% look_bootstrap interval, the sign-flip p over looks, the MDE from the bootstrap
    SE; and each look's effect (pooled over its seeds and layouts) and their spread."""
    diff = np.asarray(diff, dtype=np.float64)
    if diff.ndim != 3 or diff.shape[1] < 2:
        raise ValueError(f"a look-level effect needs a (seeds, looks, layouts) array with >= 2 looks, got shape {diff.shape}")
    boot = look_bootstrap(diff, draws, seed, resample_layouts)
    se = float(boot.std(ddof=1))
    per_look = diff.mean(axis=(0, 2))  # (G,)
    return {"effect_pts": 100 * float(diff.mean()),
            "ci95": [100 * float(np.quantile(boot, 0.025)), 100 * float(np.quantile(boot, 0.975))],
            "p_value": sign_flip_p(per_look, seed=seed), "standard_error_pts": 100 * se,
            "min_detectable_effect_pts": 100 * (Z95 + Z80) * se,
            "discordant_fraction": float(np.mean(diff != 0)),
            "episodes": int(diff.size), "layouts": int(diff.shape[1] * diff.shape[2]), "seeds": int(diff.shape[0]),
            "looks": int(diff.shape[1]), "layouts_per_look": int(diff.shape[2]), "unit": "look",
            "per_look_pts": [100 * float(x) for x in per_look], "look_sd_pts": 100 * float(per_look.std(ddof=1))}


def ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of x (N,), ties sharing the mean of their ranks."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    out = np.empty(len(x))
    sorted_x = x[order]
    start = 0
    while start < len(x):
        stop = start + 1
        while stop < len(x) and sorted_x[stop] == sorted_x[start]:
            stop += 1
        out[order[start:stop]] = (start + stop + 1) / 2  # the mean of ranks start+1 ... stop
        start = stop
    return out


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman's rank correlation (Pearson's on tie-averaged ranks); None when either is constant."""
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])
