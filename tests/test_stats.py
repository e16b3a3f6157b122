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


# ----------------------------------------------------------------------------------------------
# The look as the unit (docs/experiments/unit_of_appearance.md): diff (seeds, looks, layouts)
# ----------------------------------------------------------------------------------------------
def simulated_looks(rng, seeds: int, looks: int, layouts: int, effect: float, look_sd: float, look_difficulty: bool):
    """One simulated paired evaluation (S, G, L): look difficulty q_g ~ U(0.2, 0.7) (or 0.45 for every
    look), a look's own effect ~ N(effect, look_sd^2), layouts q_g + N(0, 0.1), a seed's luck shifting
    every episode by N(0, 0.05) and its effect by N(0, 0.05)."""
    q = rng.uniform(0.2, 0.7, looks) if look_difficulty else np.full(looks, 0.45)  # (G,)
    look_effect = effect + look_sd * rng.normal(size=looks)  # (G,)
    p_layout = q[:, None] + 0.1 * rng.normal(size=(looks, layouts))  # (G, L)
    p_base = p_layout[None] + 0.05 * rng.normal(size=(seeds, 1, 1))  # (S, G, L)
    p_ours = p_base + look_effect[None, :, None] + 0.05 * rng.normal(size=(seeds, 1, 1))
    base = rng.random(p_base.shape) < np.clip(p_base, 0, 1)
    ours = rng.random(p_ours.shape) < np.clip(p_ours, 0, 1)
    return ours.astype(float) - base.astype(float)


def look_coverage(look_sd: float, look_difficulty: bool, datasets: int = 200, seeds: int = 3, looks: int = 48,
                  layouts: int = 4, effect: float = 0.10, draws: int = 300) -> dict:
    """For both look bootstraps and the two-level pigeonhole (seeds x all layouts) on the same data:
    coverage of the true effect by the 95% percentile interval, the mean bootstrap SE over the SD of
    the estimate across datasets, and the mean ratio of each SE to the two-level one."""
    rng = np.random.default_rng(17 + int(100 * look_sd) + looks)
    boots = {"looks": lambda d, s: stats.look_bootstrap(d, draws, s),
             "two-stage": lambda d, s: stats.look_bootstrap(d, draws, s, resample_layouts=True),
             "two-level": lambda d, s: pigeonhole_bootstrap(d.reshape(d.shape[0], -1), draws, s)}
    covered, errors, estimates = {n: 0 for n in boots}, {n: [] for n in boots}, []
    for _ in range(datasets):
        diff = simulated_looks(rng, seeds, looks, layouts, effect, look_sd, look_difficulty)
        seed = int(rng.integers(1 << 30))
        for name, bootstrap in boots.items():
            b = bootstrap(diff, seed)
            covered[name] += np.quantile(b, 0.025) <= effect <= np.quantile(b, 0.975)
            errors[name].append(b.std(ddof=1))
        estimates.append(diff.mean())
    sd = np.std(estimates)
    return {n: {"coverage": covered[n] / datasets, "se_ratio": float(np.mean(errors[n]) / sd),
                "se_vs_two_level": float(np.mean(np.array(errors[n]) / np.array(errors["two-level"])))} for n in boots}


def test_the_look_interval_covers_a_known_effect_that_varies_by_look():
    # 3 seeds x 48 looks x 4 layouts, each look with its own effect (SD 15 points): the look bootstrap
    # covers the mean effect over looks at least nominally, conservative by about 1.15x in SE.
    r = look_coverage(look_sd=0.15, look_difficulty=True)
    assert r["looks"]["coverage"] >= 0.92 and 0.95 <= r["looks"]["se_ratio"] <= 1.45, r
    # The two-stage bootstrap (layouts resampled again inside each drawn look) is wider still.
    assert r["two-stage"]["se_vs_two_level"] > r["looks"]["se_vs_two_level"] + 0.1, r


def test_without_look_variance_the_look_interval_is_the_two_level_one():
    r = look_coverage(look_sd=0.0, look_difficulty=False)
    assert 0.93 <= r["looks"]["se_vs_two_level"] <= 1.07, r  # the same SE on the same data, to sampling
    assert r["looks"]["coverage"] >= 0.93 and r["two-level"]["coverage"] >= 0.93, r
    # The two-stage one counts the layouts' variance twice: about 1.2x the two-level SE (the rule in
    # docs/experiments/unit_of_appearance.md excludes it as the default for this).
    assert r["two-stage"]["se_vs_two_level"] >= 1.12, r


def test_the_two_level_interval_misses_with_few_looks_and_a_look_effect():
    # The old protocol's shape, 8 looks x 30 layouts: treating the looks as fixed undercovers badly
    # (about 0.75); resampling the looks restores it.
    r = look_coverage(look_sd=0.15, look_difficulty=True, looks=8, layouts=30)
    assert r["two-level"]["coverage"] <= 0.85 and r["two-level"]["se_ratio"] <= 0.8, r
    assert r["looks"]["coverage"] >= 0.88 and r["looks"]["se_ratio"] >= 0.85, r


def test_look_bootstrap_keeps_a_drawn_looks_layouts_together():
    diff = np.array([[[1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]])  # (S=1, G=3, L=2); look means 0, 1, 0
    kept = stats.look_bootstrap(diff, draws=3000, seed=1)
    assert set(np.round(kept * 3, 9)) <= {0.0, 1.0, 2.0, 3.0}  # means of three whole looks' means
    resampled = stats.look_bootstrap(diff, draws=3000, seed=1, resample_layouts=True)
    assert set(np.round(resampled * 6).astype(int)) - set(np.round(kept * 6).astype(int))  # e.g. look 0 as (1, 1)
    assert kept.mean() == pytest.approx(diff.mean(), abs=0.03)
    assert np.all(stats.look_bootstrap(np.full((2, 4, 3), 0.25), draws=40) == 0.25)


def brute_force_look_p(diff: np.ndarray) -> float:
    """Swap the two policies in every subset of looks (all seeds and layouts of a look at once)."""
    observed = abs(diff.mean())
    hits = [abs((diff * np.array(flip)[None, :, None]).mean()) >= observed - 1e-12
            for flip in itertools.product((1.0, -1.0), repeat=diff.shape[1])]
    return float(np.mean(hits))


def test_look_effect_against_definitions():
    rng = np.random.default_rng(8)
    diff = (rng.random((3, 7, 4)) < 0.6).astype(float) - (rng.random((3, 7, 4)) < 0.45)
    e = stats.look_effect(diff, draws=500)
    assert e["effect_pts"] == pytest.approx(100 * diff.mean()) and e["ci95"][0] <= e["effect_pts"] <= e["ci95"][1]
    assert e["p_value"] == pytest.approx(brute_force_look_p(diff))
    assert e["per_look_pts"] == pytest.approx([100 * diff[:, g].mean() for g in range(7)])
    assert (e["looks"], e["layouts_per_look"], e["layouts"], e["seeds"], e["episodes"]) == (7, 4, 28, 3, 84)
    assert e["min_detectable_effect_pts"] == pytest.approx((stats.Z95 + stats.Z80) * e["standard_error_pts"])
    with pytest.raises(ValueError, match="2 looks"):
        stats.look_effect(np.ones((3, 1, 4)))


def test_spearman_against_scipy():
    from scipy.stats import spearmanr
    rng = np.random.default_rng(2)
    for trial in range(5):
        x, y = rng.integers(0, 4 + trial, 40), rng.normal(size=40) + 0.1 * trial * np.arange(40)
        assert stats.spearman(x, y) == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)
    assert stats.ranks(np.array([3.0, 1.0, 3.0, 2.0])) == pytest.approx([3.5, 1.0, 3.5, 2.0])
    assert stats.spearman(np.ones(5), np.arange(5)) is None
