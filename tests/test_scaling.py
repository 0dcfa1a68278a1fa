"""The scaling fit: a known exponent is recovered with censored cells kept, and dropping them biases it."""

import numpy as np

from paamp_bench.scaling import growth_fit, tobit_slope


def synthetic(beta, limit_ms, seed=1, systems=4, log_size=True):
    rng = np.random.default_rng(seed)
    sizes = np.array([25, 50, 100, 200, 400]) if log_size else np.arange(2, 13)
    rows = []
    for s in range(systems):
        a = rng.normal(0, 0.5)
        for x in sizes:
            f = np.log(x) if log_size else x
            t = np.exp(a + beta * f + rng.normal(0, 0.3))
            rows.append((min(t, limit_ms), x, s, t >= limit_ms))
    t, x, g, c = map(np.array, zip(*rows))
    return t, x, g, c


def test_a_known_exponent_is_inside_the_interval_with_censored_cells():
    t, x, g, c = synthetic(1.5, limit_ms=2000.0)
    assert 3 <= c.sum() < len(c)  # some cells hit the limit
    fit = growth_fit(t, x, g, c, log_size=True, bootstrap=100)
    assert fit.ok and fit.censored == c.sum() and fit.systems == 4
    assert fit.low <= 1.5 <= fit.high and abs(fit.beta - 1.5) < 0.25
    # dropping the censored cells, or counting them at the limit, bends the curve down
    y = np.log(t)
    naive = tobit_slope(y, np.log(x), g, np.zeros_like(c))
    assert naive < fit.beta - 0.1


def test_a_semilog_rate_is_recovered():
    t, x, g, c = synthetic(0.7, limit_ms=np.inf, log_size=False)
    fit = growth_fit(t, x, g, c, log_size=False, bootstrap=100)
    # 44 cells, noise 0.3: the slope's standard error is about 0.015
    assert fit.censored == 0 and abs(fit.beta - 0.7) < 0.05 and fit.low < fit.beta < fit.high < fit.low + 0.15


def test_one_size_or_all_censored_is_not_a_fit():
    assert not growth_fit([1.0, 2.0], [50, 50], [0, 1], [False, False], log_size=True).ok
    assert not growth_fit([9.0, 9.0], [50, 100], [0, 0], [True, True], log_size=True).ok


def test_the_likelihood_gradient_matches_finite_differences():
    from scipy.optimize import approx_fprime

    from paamp_bench.scaling import _negloglik

    rng = np.random.default_rng(0)
    y, x = rng.normal(size=30), rng.normal(size=30)
    g, c = rng.integers(0, 3, 30), rng.random(30) < 0.3
    p = rng.normal(size=5)
    numeric = approx_fprime(p, lambda q: _negloglik(q, y, x, g, c, 3)[0], 1e-7)
    assert np.allclose(numeric, _negloglik(p, y, x, g, c, 3)[1], atol=1e-5)
