"""common/stats.py against independent references: the bootstrap interval's coverage on simulated
paired data with a known effect, the permutation p-value against a brute-force enumeration of
label swaps on the raw outcomes, the Monte Carlo path against the exact one, the sign test against
the binomial sum written out."""
import itertools
import math

import numpy as np
import pytest

import common.stats as stats
from common.stats import layout_permutation_p, paired_effect, pigeonhole_bootstrap, sign_test


def test_sign_test_against_the_binomial_sum():
    for a, b in ((5, 0), (7, 3), (2, 9), (0, 0), (4, 4)):
        m = a + b
        # P(X <= min) + P(X >= max) under Binomial(m, 1/2), written out term by term
        tail = sum(math.comb(m, i) for i in range(m + 1) if i <= min(a, b) or i >= max(a, b)) / 2 ** m if m else 1.0
        assert sign_test(a, b) == pytest.approx(min(1.0, tail))


def brute_force_permutation_p(ours: np.ndarray, base: np.ndarray) -> float:
    """Swap the two policies' outcomes within every subset of layouts (all seeds of a layout at
    once), recompute |mean(ours) - mean(base)| on the swapped data, count those >= the observed."""
    observed = abs(ours.mean() - base.mean())
    count, total = 0, 0
    for swap in itertools.product((False, True), repeat=ours.shape[1]):
        swap = np.array(swap)
        a = np.where(swap[None, :], base, ours)
        b = np.where(swap[None, :], ours, base)
        count += abs(a.mean() - b.mean()) >= observed - 1e-12
        total += 1
    return count / total


def test_permutation_p_equals_a_brute_force_enumeration():
    rng = np.random.default_rng(3)
    for trial in range(6):
        seeds, layouts = (1, 2, 3)[trial % 3], 6 + trial
        ours = (rng.random((seeds, layouts)) < 0.7).astype(float)
        base = (rng.random((seeds, layouts)) < 0.4).astype(float)
        assert layout_permutation_p(ours - base) == pytest.approx(brute_force_permutation_p(ours, base))
    assert layout_permutation_p(np.zeros((2, 5))) == 1.0
    assert layout_permutation_p(np.ones((1, 4))) == pytest.approx(2 / 16)  # all four layouts one way


def test_monte_carlo_permutation_agrees_with_the_exact_one(monkeypatch):
    rng = np.random.default_rng(5)
    diff = (rng.random((2, 14)) < 0.6).astype(float) - (rng.random((2, 14)) < 0.4).astype(float)
    exact = layout_permutation_p(diff)
    monkeypatch.setattr(stats, "EXACT_MAX_LAYOUTS", 0)
    assert layout_permutation_p(diff, draws=20000, seed=1) == pytest.approx(exact, abs=0.015)


def simulated_coverage(seeds: int, datasets: int = 300, layouts: int = 60, true_effect: float = 0.10):
    """Simulated paired evaluations: layouts of varying difficulty q_l (drawn anew per dataset), a
    training run's luck shifting every layout of a seed alike, ours succeeding with probability 0.1
    higher. Returns (coverage of the true effect by the 95% interval, mean bootstrap SE / the SD
    of the estimate across datasets)."""
    rng = np.random.default_rng(seeds)
    covered, estimates, errors = 0, [], []
    for _ in range(datasets):
        q = rng.uniform(0.2, 0.7, layouts)  # (L,)
        p_base = np.clip(q[None] + rng.normal(0, 0.05, (seeds, 1)), 0, 1)  # (S, L)
        base = rng.random((seeds, layouts)) < p_base
        ours = rng.random((seeds, layouts)) < np.clip(p_base + true_effect, 0, 1)
        e = paired_effect(ours.astype(float) - base.astype(float), draws=400, seed=int(rng.integers(1 << 30)))
        covered += e["ci95"][0] <= 100 * true_effect <= e["ci95"][1]
        estimates.append(e["effect_pts"]), errors.append(e["standard_error_pts"])
    return covered / datasets, np.mean(errors) / np.std(estimates)


def test_bootstrap_interval_covers_a_known_effect():
    # One seed: resampling layouts is the whole story; the interval is close to exact.
    coverage, se_ratio = simulated_coverage(seeds=1)
    assert 0.91 <= coverage <= 0.985 and 0.85 <= se_ratio <= 1.15, (coverage, se_ratio)
    # Three seeds: resampling three seeds with replacement makes the pigeonhole bootstrap
    # conservative (Owen 2007): it covers at least nominally, and its SE stays within 1.7x the truth.
    coverage, se_ratio = simulated_coverage(seeds=3)
    assert coverage >= 0.93 and 1.0 <= se_ratio <= 1.7, (coverage, se_ratio)


def test_pigeonhole_bootstrap_resamples_rows_and_columns():
    diff = np.array([[1.0, 0.0, -1.0, 1.0], [0.0, 0.0, 1.0, 1.0]])
    boot = pigeonhole_bootstrap(diff, draws=2000, seed=0)
    assert boot.shape == (2000,) and boot.mean() == pytest.approx(diff.mean(), abs=0.03)
    assert set(np.round(boot * 8).astype(int)) <= set(range(-8, 9))  # means of 2 x 4 cells drawn from diff
    assert np.all(pigeonhole_bootstrap(np.full((3, 5), 0.5), draws=50) == 0.5)


def test_paired_effect_fields_and_bad_input():
    diff = np.array([[1.0, 0.0, 1.0, -1.0, 0.0, 1.0]])
    e = paired_effect(diff, draws=500)
    assert e["effect_pts"] == pytest.approx(100 * 2 / 6)
    assert e["ci95"][0] <= e["effect_pts"] <= e["ci95"][1]
    assert (e["episodes"], e["layouts"], e["seeds"]) == (6, 6, 1)
    assert e["discordant_fraction"] == pytest.approx(4 / 6)
    assert e["min_detectable_effect_pts"] == pytest.approx((stats.Z95 + stats.Z80) * e["standard_error_pts"])
    with pytest.raises(ValueError, match="2 layouts"):
        paired_effect(np.ones((3, 1)))
