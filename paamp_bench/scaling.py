"""Growth of solve time along a scaling family, with censored cells kept: a Tobit fit and a bootstrap.

A family varies one size x (library size m, fixed horizon l) with everything else fixed. Per method
the model is

    log t_ij = a_i + beta * f(x_j) + eps_ij,   eps ~ N(0, sigma^2),

with one intercept a_i per system i, f = log for m (beta is the exponent of t ~ m^beta: the curve is
straight on log-log axes) and f = identity for l (beta is a rate: t grows by e^beta per segment,
straight on semi-log axes). A cell that hit its time limit is right-censored at log(limit): it says
t >= limit, and enters the likelihood as P(log t >= log limit) instead of being dropped (dropping
the slowest cells would bend every curve down) or counted at its limit (which would, too). The
maximum-likelihood estimate is found by scipy (L-BFGS-B on a, beta, log sigma); the 95 % interval
is the percentile interval of beta over `BOOTSTRAP` resamples of the cells, drawn with replacement
within each system (stratified, so that every system keeps its intercept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.stats import norm

BOOTSTRAP = 200


@dataclass(frozen=True)
class GrowthFit:
    """beta with its 95 % bootstrap interval; cells, how many are censored, systems; ok False when the
    data cannot identify beta (fewer than two distinct sizes, or every cell censored)."""

    beta: float
    low: float
    high: float
    cells: int
    censored: int
    systems: int
    ok: bool


def _negloglik(params: np.ndarray, y: np.ndarray, x: np.ndarray, group: np.ndarray, cens: np.ndarray,
               groups: int) -> tuple[float, np.ndarray]:
    """The censored model's negative log-likelihood and its gradient in (a, beta, log sigma)."""
    a, beta, log_sigma = params[:groups], params[groups], params[groups + 1]
    sigma = np.exp(log_sigma)
    z = (y - a[group] - beta * x) / sigma
    ll = np.where(cens, norm.logsf(z), norm.logpdf(z) - log_sigma)
    # d ll / d mu: z / sigma (observed), lambda(z) / sigma (censored, lambda = pdf / sf, the inverse Mills ratio)
    mills = np.exp(norm.logpdf(z) - norm.logsf(z))
    d_mu = np.where(cens, mills, z) / sigma
    d_log_sigma = np.where(cens, mills * z, z * z - 1.0)
    grad = np.concatenate([np.bincount(group, weights=d_mu, minlength=groups), [d_mu @ x], [d_log_sigma.sum()]])
    return -float(ll.sum()), -grad


def tobit_slope(y: np.ndarray, x: np.ndarray, group: np.ndarray, cens: np.ndarray) -> float:
    """The maximum-likelihood beta of the censored model (module docstring); nan if not identified."""
    _, group = np.unique(group, return_inverse=True)
    groups = int(group.max()) + 1
    if len(np.unique(x)) < 2 or cens.all():
        return float("nan")
    # start from least squares on the uncensored cells (censored ones at their limit)
    X = np.column_stack([np.eye(groups)[group], x])
    start = np.linalg.lstsq(X, y, rcond=None)[0]
    resid = y - X @ start
    p0 = np.concatenate([start, [np.log(max(resid.std(), 0.05))]])
    bounds = [(None, None)] * (groups + 1) + [(np.log(1e-3), np.log(10.0))]
    res = minimize(_negloglik, p0, args=(y, x, group, cens, groups), method="L-BFGS-B", jac=True, bounds=bounds)
    return float(res.x[groups])


def growth_fit(t_ms, size, system, censored, log_size: bool, seed: int = 0, bootstrap: int = BOOTSTRAP) -> GrowthFit:
    """Fit t against size (module docstring): log-log when log_size, else semi-log."""
    t = np.asarray(t_ms, float)
    x = np.log(np.asarray(size, float)) if log_size else np.asarray(size, float)
    y = np.log(np.maximum(t, 1e-3))
    g = np.asarray(system)
    c = np.asarray(censored, bool)
    n_sys = len(np.unique(g))
    beta = tobit_slope(y, x, g, c)
    if not np.isfinite(beta):
        return GrowthFit(float("nan"), float("nan"), float("nan"), len(t), int(c.sum()), n_sys, False)
    rng = np.random.default_rng(seed)
    strata = [np.flatnonzero(g == s) for s in np.unique(g)]
    draws = []
    for _ in range(bootstrap):
        idx = np.concatenate([rng.choice(s, size=len(s), replace=True) for s in strata])
        b = tobit_slope(y[idx], x[idx], g[idx], c[idx])
        if np.isfinite(b):
            draws.append(b)
    low, high = (np.percentile(draws, [2.5, 97.5]) if len(draws) >= 20 else (np.nan, np.nan))
    return GrowthFit(beta, float(low), float(high), len(t), int(c.sum()), n_sys, True)
