"""Exact, mergeable settling statistics (niasa_jax.stats) against independent references:
``np.quantile`` (bit for bit), exact rational arithmetic (``statistics``, ``fractions``), the
delta-method and jackknife standard errors written from their formulas (tests/reference_stats.py),
and the coverage of the 95 % interval over many
synthetic paired studies whose true reduction is known in closed form."""

import math
import statistics
from fractions import Fraction

import numpy as np
import pytest

import reference_stats as RS
from niasa_jax.studies.experiment import reduction_se_pct
from niasa_jax.engine.stats import Z95, PairedStats, SettleStats, exact_cross, exact_sums, reduction_pct

DT = 1.0 / 8000  # servo period [s]
K_END = 1232  # first sample at the profile end (0.154 s at 8 kHz)


def settle_arrays(rng, n, bands=2, n_steps=8000, unsettled=0.1, lead=0.0):
    """Settle indices and times as the simulator forms them: t = (k - k_end) dt + lead, +inf if not settled."""
    idx = rng.integers(K_END, n_steps, size=(n, bands))
    idx = np.sort(idx, axis=1)[:, ::-1].copy()  # wider bands settle no later (not needed, but realistic)
    t = (idx - K_END).astype(np.float64) * DT + lead
    off = rng.random((n, bands)) < unsettled
    t[off], idx[off] = np.inf, n_steps
    return t, idx


def test_exact_sums_equal_rational_arithmetic():
    rng = np.random.default_rng(0)
    for x in (rng.random(1000) * 0.8, np.array([0.0, 1e-300, 5e-324, 3.0]), np.round(rng.random(500) * 6000) * DT, np.zeros(0)):
        s1, s2 = exact_sums(x)
        assert s1 == sum(map(Fraction, x)) and s2 == sum(Fraction(v) ** 2 for v in x)
    a, b = rng.random(300), np.round(rng.random(300) * 100) * DT
    assert exact_cross(a, b) == (sum(map(Fraction, a)), sum(map(Fraction, b)),
                                 sum(Fraction(u) * Fraction(v) for u, v in zip(a, b)))


@pytest.mark.parametrize("lead", [0.0, 0.37 * DT])
def test_histogram_statistics_equal_numpy_and_exact_arithmetic(lead):
    """Median/p95 bit for bit np.quantile; mean the correctly rounded exact mean (statistics.mean is
    exact); std within one ulp of statistics.stdev (exact sum of squares); in any chunking."""
    rng = np.random.default_rng(1)
    for case in range(60):
        n = int(rng.integers(1, 2500))
        t, idx = settle_arrays(rng, n, unsettled=[0.0, 0.1, 0.6, 1.0][case % 4], lead=lead)
        whole = SettleStats([3, 5], 8000)
        whole.add(t, idx)
        parts = SettleStats([3, 5], 8000)
        for p in np.array_split(rng.permutation(n), int(rng.integers(1, 6))):
            chunk = SettleStats([3, 5], 8000)
            chunk.add(t[p], idx[p])
            parts.merge(chunk)
        assert parts.summary() == whole.summary() and whole.uniform
        for j, key in enumerate(("3", "5")):
            s = whole.summary()[key]
            col = t[:, j]
            ok = col[np.isfinite(col)]
            q = np.where(np.isfinite(col), col, 1e300)
            for name, qq in (("median_ms", 0.5), ("p95_ms", 0.95)):
                ref = float(np.quantile(q, qq))
                assert s[name] == (None if ref > 1e299 else ref * 1e3), (name, n)
            assert s["settled_fraction"] == ok.size / n and s["unsettled"] == n - ok.size
            if ok.size == 0:
                assert s["mean_ms"] is None and s["std_ms"] is None
                continue
            assert s["mean_ms"] == float(statistics.mean(map(Fraction, ok)) * 1000)
            assert s["mean_ms"] == pytest.approx(ok.mean() * 1e3, rel=1e-14)  # what numpy gave before
            if ok.size > 1:
                ref_std = float(statistics.stdev(map(Fraction, ok * 1000)))
                assert abs(s["std_ms"] - ref_std) <= math.ulp(ref_std)
                assert s["mean_se_ms"] == pytest.approx(s["std_ms"] / math.sqrt(ok.size), rel=1e-15)


def test_statistics_survive_serialisation_and_do_not_grow_with_trials():
    rng = np.random.default_rng(2)
    s = SettleStats([3, 5, 10], 8000)
    t, idx = settle_arrays(rng, 5000, bands=3)
    s.add(t, idx)
    size = len(s.to_bytes())
    back = SettleStats.from_bytes(s.to_bytes())
    assert back.summary() == s.summary() and back.to_bytes() == s.to_bytes()
    for _ in range(20):
        t, idx = settle_arrays(rng, 5000, bands=3)
        s.add(t, idx)
    assert s.trials == 105000
    assert s.counts.nbytes + s.values.nbytes < 0.5e6  # ~16 bytes per servo sample and band, whatever the trials
    assert len(s.to_bytes()) < 1.2 * size + 2000  # the exact sums grow by a few digits, nothing per trial


def _paired(tp, tn):
    pid, nia = SettleStats.from_times(tp[:, None], [3]), SettleStats.from_times(tn[:, None], [3])
    pair = PairedStats("pid", "niasa", 1)
    pair.add(tp[:, None], tn[:, None])
    red = reduction_pct(pid.summary(), nia.summary())
    return red["3"], pair.reduction_ci95_pct(pid, nia, red)["3"]


def test_reduction_interval_is_the_paired_delta_method():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(2, 400))
    tp = np.exp(-1.6 + 0.8 * z[0])
    tn = 0.2 * tp * np.exp(0.3 * z[1])
    # every trial settled: the textbook paired form sd(N - rP) / (sqrt(n) mean P) (tests/reference_stats.py)
    r, ci = _paired(tp, tn)
    se = RS.delta_se_pct(tp, tn)
    assert (ci[1] - ci[0]) / 2 == pytest.approx(Z95 * se, rel=1e-12)
    assert (ci[0] + ci[1]) / 2 == pytest.approx(r, rel=1e-14)
    assert r == pytest.approx(100 * (1 - tn.mean() / tp.mean()), rel=1e-14)
    # the jackknife, another estimator of the same error, agrees to first order (measured 0.75 % apart, bound 3 %)
    assert se == pytest.approx(RS.jackknife_se_pct(tp, tn), rel=0.03)
    # experiment.reduction_se_pct (the Fig. 10 error bars) is the same formula; it drops the unsettled
    assert reduction_se_pct(tp, tn) == pytest.approx(se, rel=1e-12)
    cut = tp.copy()
    cut[:40] = np.inf
    assert reduction_se_pct(cut, tn) == pytest.approx(RS.delta_se_pct(tp[40:], tn[40:]), rel=1e-12)
    # some trials unsettled under one controller or both: the per-trial linearisation, evaluated directly
    tp[rng.random(400) < 0.15] = np.inf
    tn[rng.random(400) < 0.05] = np.inf
    r, ci = _paired(tp, tn)
    assert (ci[1] - ci[0]) / 2 == pytest.approx(100 * Z95 * math.sqrt(RS.influence_var(tp, tn)), rel=1e-10)
    # pairing matters: the same numbers with the NIASA trials shuffled (unpaired) give another width
    r2, ci2 = _paired(tp, rng.permutation(tn))
    assert r2 == r and abs((ci2[1] - ci2[0]) - (ci[1] - ci[0])) > 0.05 * (ci[1] - ci[0])


def test_reduction_interval_covers_the_true_reduction_95_percent_of_the_time():
    """800 independent synthetic studies of 250 paired moves (correlated lognormal settling times,
    10 % / 2 % unsettled at random): the true reduction 100 (1 - E[N]/E[P]) is known in closed form.
    Coverage must be 95 % within sampling error (binomial sd 0.8 %); measured 94.9 % (seed 4; seed 5: 93.6 %)."""
    rng = np.random.default_rng(4)
    mu_p, s_p, mu_n, s_n, rho = math.log(0.2), 0.8, math.log(0.035), 0.35, 0.6
    truth = 100 * (1 - math.exp(mu_n + s_n ** 2 / 2) / math.exp(mu_p + s_p ** 2 / 2))
    hits, n_studies = 0, 800
    for _ in range(n_studies):
        z1 = rng.normal(size=250)
        z2 = rho * z1 + math.sqrt(1 - rho ** 2) * rng.normal(size=250)
        tp, tn = np.exp(mu_p + s_p * z1), np.exp(mu_n + s_n * z2)
        tp[rng.random(250) < 0.10] = np.inf  # unsettled independently of the value: the settled mean stays unbiased
        tn[rng.random(250) < 0.02] = np.inf
        _, ci = _paired(tp, tn)
        hits += ci[0] <= truth <= ci[1]
    assert 0.925 <= hits / n_studies <= 0.975, hits / n_studies
