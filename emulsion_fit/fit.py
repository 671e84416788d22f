"""Fit of log A_cal against log A_mea with errors on both axes (paper Eq. 7).

Estimators (x = ln A_mea, y = ln A_cal, y = ln a + b x):

``effective_variance`` (default)
    The geometry (A_cal = pi R xi from the reconstruction) is the regressor and the facet area
    responds with a multiplicative scatter s plus the measurement noise sigma_A:
    A_mea,i = mu_i + e_i, mu_i = (A_cal,i / a)^(1/b), and the error variance of each contact is
    the effective variance (Orear, Am. J. Phys. 50, 912, 1982) of both axes,
    v_i = sigma_A,i^2 + s^2 mu_i^2 + (mu_i / (b A_cal,i))^2 sigma_Acal,i^2.
    (ln a, b) minimise sum (A_mea,i - mu_i)^2 / v_i, with s set by sum r_i^2 / v_i = N - 2;
    mu is a mean, and for lognormal scatter the reported a is the median law's,
    ln a = ln a_mean + b s^2 / 2 (the plant's A_cal = a A^b eps with median(eps) = 1).
    Working on A_mea itself (not its logarithm) keeps faint and even negative measured areas
    without the bias of log(noisy value), so contacts are selected on the regressor A_cal only
    and the selection does not bias b.
``moment`` (default)
    Errors-in-variables method-of-moments estimator with known x-error variance
    (Fuller, *Measurement Error Models*, 1987, Sec. 1.2): b = S_xy / (S_xx - mean(sx_i^2)),
    with sx_i the standard error of ln A_mea of each contact from the image noise. It stays
    consistent whatever the (unknown) error and scatter on y.
``deming``
    Deming regression with error-variance ratio lambda = var(y err) / var(x err)
    (``deming_ratio``; 1 is orthogonal regression).
``ols``
    Ordinary least squares of y on x (biased towards 0 when x is noisy), for comparison.

Confidence intervals are percentile intervals of a bootstrap over contacts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from . import StackError

METHODS = ("effective_variance", "moment", "deming", "ols")


#: bounds of (b, ln a) in the effective-variance fit: an estimate on them is no fit
_BOUNDS_LO = np.array([0.2, -10.0])
_BOUNDS_HI = np.array([5.0, 10.0])


@numba.njit(cache=True)
def _frozen_variance_cost(A_m, ln_A_c, sq, b, la):
    c = 0.0
    for i in range(A_m.shape[0]):
        r = (A_m[i] - math.exp((ln_A_c[i] - la) / b)) / sq[i]
        c += r * r
    return c


@numba.njit(cache=True)
def _frozen_variance_solve(A_m, ln_A_c, sq, x, lo, hi):
    """(b, ln a) minimising sum ((A_m - mu) / sq)^2, mu = exp((ln A_c - ln a) / b), with sq
    held fixed, inside the box [lo, hi]: projected Gauss-Newton with step halving, a
    parameter on its bound and pushed outwards held there. ``x`` is the start, overwritten."""
    cost = _frozen_variance_cost(A_m, ln_A_c, sq, x[0], x[1])
    for _it in range(200):
        b, la = x[0], x[1]
        h00 = h01 = h11 = g0 = g1 = 0.0
        for i in range(A_m.shape[0]):
            u = (ln_A_c[i] - la) / b
            mu = math.exp(u)
            r = (A_m[i] - mu) / sq[i]
            # d r / d b = mu u / (b sq), d r / d ln a = mu / (b sq)
            j1 = mu / (b * sq[i])
            j0 = j1 * u
            h00 += j0 * j0
            h01 += j0 * j1
            h11 += j1 * j1
            g0 += j0 * r
            g1 += j1 * r
        free0 = not ((b <= lo[0] and g0 > 0) or (b >= hi[0] and g0 < 0))
        free1 = not ((la <= lo[1] and g1 > 0) or (la >= hi[1] and g1 < 0))
        d0 = d1 = 0.0
        if free0 and free1:
            det = h00 * h11 - h01 * h01
            if det <= 1e-300:
                break
            d0 = -(h11 * g0 - h01 * g1) / det
            d1 = -(h00 * g1 - h01 * g0) / det
        elif free0 and h00 > 0:
            d0 = -g0 / h00
        elif free1 and h11 > 0:
            d1 = -g1 / h11
        else:
            break
        t = 1.0
        moved = False
        for _half in range(40):
            nb = min(max(b + t * d0, lo[0]), hi[0])
            nl = min(max(la + t * d1, lo[1]), hi[1])
            c_new = _frozen_variance_cost(A_m, ln_A_c, sq, nb, nl)
            if c_new <= cost:
                moved = True
                break
            t *= 0.5
        if not moved:
            break
        step = max(abs(nb - b), abs(nl - la))
        x[0], x[1], cost = nb, nl, c_new
        if step < 1e-12:
            break


@numba.njit(cache=True)
def _effective_variance_core(A_m, A_c, sA, sAc, b, la, n_iter, lo, hi):
    ln_A_c = np.log(A_c)
    n = A_m.shape[0]
    sq = np.empty(n)
    mu = np.empty(n)
    tail = np.empty(n)
    x = np.array([b, la])
    s2 = 0.05
    for _ in range(n_iter):
        # iteratively reweighted: the variances are frozen at the previous estimate during each
        # solve (quasi-likelihood); letting v depend on the parameters inside the solve biases
        # mu upwards (larger mu, larger v, smaller chi^2), i.e. a low by ~1 %
        for i in range(n):
            mu0 = math.exp((ln_A_c[i] - x[1]) / x[0])
            t = mu0 / (x[0] * A_c[i])
            sq[i] = math.sqrt(sA[i] ** 2 + s2 * mu0 * mu0 + t * t * sAc[i] ** 2)
        # a start outside the bounds (degenerate data: facets below the noise) is moved in
        for a in range(2):
            x[a] = min(max(x[a], lo[a] + 1e-9), hi[a] - 1e-9)
        _frozen_variance_solve(A_m, ln_A_c, sq, x, lo, hi)
        # moment condition for the scatter: sum r^2 / v = N - 2, solved by bisection in s^2
        for i in range(n):
            mu[i] = math.exp((ln_A_c[i] - x[1]) / x[0])
            t = mu[i] / (x[0] * A_c[i])
            tail[i] = t * t * sAc[i] ** 2
        s_lo, s_hi = 0.0, 4.0
        for _k in range(40):
            mid = 0.5 * (s_lo + s_hi)
            chi2 = 0.0
            for i in range(n):
                chi2 += (A_m[i] - mu[i]) ** 2 / (sA[i] ** 2 + mid * mu[i] * mu[i] + tail[i])
            if chi2 > n - 2:
                s_lo = mid
            else:
                s_hi = mid
        s2 = 0.5 * (s_lo + s_hi)
    return x[0], x[1], math.sqrt(s2)


@numba.njit(parallel=True, cache=True)
def _effective_variance_bootstrap(A_m, A_c, sA, sAc, b, la, n_iter, lo, hi, idx, out):
    """out[k] = (b, ln a of the median law) of the fit to the contacts idx[k], from (b, la).
    Replicates in parallel."""
    for k in numba.prange(idx.shape[0]):
        j = idx[k]
        bb, cc, ss = _effective_variance_core(A_m[j], A_c[j], sA[j], sAc[j], b, la, n_iter, lo, hi)
        out[k, 0] = bb
        out[k, 1] = cc + bb * ss * ss / 2


def _effective_variance_fit(A_m, A_c, sA, sAc, start=None, n_iter=6):
    """(b, ln a, s) of the effective-variance fit (see module notes)."""
    if start is None:
        ok = A_m > 0
        x, y = np.log(A_m[ok]), np.log(A_c[ok])
        b0 = np.mean((y - y.mean()) ** 2) / max(np.mean((x - x.mean()) * (y - y.mean())), 1e-9)
        b0 = float(np.clip(b0, 0.3, 2.0))
        start = (b0, float(np.clip(np.mean(y) - b0 * np.mean(x), -9.9, 9.9)))
    b, la, s = _effective_variance_core(
        A_m, A_c, sA, sAc, float(start[0]), float(start[1]), n_iter, _BOUNDS_LO, _BOUNDS_HI
    )
    return float(b), float(la), float(s)


def _slope(x, y, method, sx2, lam):
    mx, my = x.mean(), y.mean()
    dx, dy = x - mx, y - my
    sxx, syy, sxy = np.mean(dx * dx), np.mean(dy * dy), np.mean(dx * dy)
    if method == "ols":
        b = sxy / sxx
    elif method == "moment":
        denom = sxx - sx2
        b = sxy / denom if denom > 0.1 * sxx else sxy / (0.1 * sxx)
    elif method == "deming":
        d = syy - lam * sxx
        b = (d + np.sqrt(d * d + 4 * lam * sxy * sxy)) / (2 * sxy)
    else:  # pragma: no cover
        raise StackError(f"fit: unknown method {method!r}")
    return b, my - b * mx


@dataclass
class PowerLawFit:
    """A_cal = a A_mea^b with bootstrap confidence intervals.

    Attributes
    ----------
    area_prefactor, area_exponent : float
        a (um^2 units) and b.
    ci_area_prefactor, ci_area_exponent, ci_force_prefactor, ci_force_exponent : (float, float)
    level : float
    n_contacts : int
    residual_rms : float
        Root-mean-square of y - (ln a + b x).
    method : str
    """

    area_prefactor: float
    area_exponent: float
    ci_area_prefactor: tuple
    ci_area_exponent: tuple
    ci_force_prefactor: tuple
    ci_force_exponent: tuple
    level: float
    n_contacts: int
    residual_rms: float
    method: str
    options: dict = field(default_factory=dict)

    @property
    def at_bound(self):
        """True if the exponent sits on the estimator's bound (0.2 or 5): no usable fit."""
        return self.method == "effective_variance" and not (
            0.2 + 1e-6 < self.area_exponent < 5.0 - 1e-6
        )

    def as_dict(self):
        return dict(
            area_prefactor=self.area_prefactor,
            area_exponent=self.area_exponent,
            at_bound=self.at_bound,
            relative_scatter=self.options.get("relative_scatter"),
            ci_area_prefactor=list(self.ci_area_prefactor),
            ci_area_exponent=list(self.ci_area_exponent),
            n_contacts=self.n_contacts,
            residual_rms=self.residual_rms,
            method=self.method,
            level=self.level,
        )


def fit_power_law(
    area_mea_um2,
    area_cal_um2,
    sigma_area_mea_um2=None,
    method="effective_variance",
    deming_ratio=1.0,
    n_bootstrap=1000,
    level=0.95,
    seed=0,
    min_contacts=5,
    sigma_area_cal_um2=None,
):
    """Fit A_cal = a A_mea^b.

    Parameters
    ----------
    area_mea_um2, area_cal_um2 : ndarray, shape (N,)
        Areas, um^2 (A_cal > 0; A_mea may be <= 0 for ``effective_variance`` only).
    sigma_area_mea_um2 : ndarray, shape (N,), optional
        Standard errors of A_mea (used by ``effective_variance`` and ``moment``; 0 if absent).
    method : {'effective_variance', 'moment', 'deming', 'ols'}
    deming_ratio : float
    n_bootstrap : int
    level : float
    seed : int
    min_contacts : int
    sigma_area_cal_um2 : ndarray, shape (N,), optional
        Standard errors of A_cal from the reconstruction (``effective_variance``).

    Returns
    -------
    PowerLawFit
    """
    if method not in METHODS:
        raise StackError(f"fit: method={method!r} not in {METHODS}")
    A_m = np.asarray(area_mea_um2, float)
    A_c = np.asarray(area_cal_um2, float)
    if A_m.shape != A_c.shape:
        raise StackError("fit: area_mea and area_cal differ in length")
    n_all = len(A_m)
    sA_all = (
        np.zeros(n_all) if sigma_area_mea_um2 is None else np.asarray(sigma_area_mea_um2, float)
    )
    sAc_all = (
        np.zeros(n_all) if sigma_area_cal_um2 is None else np.asarray(sigma_area_cal_um2, float)
    )
    if method == "effective_variance":
        ok = np.isfinite(A_m) & np.isfinite(A_c) & (A_c > 0)
    else:
        ok = np.isfinite(A_m) & np.isfinite(A_c) & (A_m > 0) & (A_c > 0)
    if ok.sum() < min_contacts:
        raise StackError(
            f"fit: {int(ok.sum())} usable contacts (positive A_mea and A_cal); "
            f"need at least {min_contacts}"
        )
    A_m, A_c, sA, sAc = A_m[ok], A_c[ok], sA_all[ok], sAc_all[ok]
    if np.ptp(A_c) == 0 or np.ptp(A_m) == 0:
        raise StackError("fit: all areas are equal; the exponent is undetermined")
    rng = np.random.default_rng(seed)
    n = len(A_m)
    boots = np.empty((n_bootstrap, 2))
    scatter = None
    if method == "effective_variance":
        if np.all(sA == 0) and np.any(A_m <= 0):
            raise StackError("fit: non-positive A_mea without standard errors")
        # mu is the mean facet area; with lognormal scatter s the plant's median law has
        # ln a_median = ln a_mean + b s^2 / 2
        b, c0, scatter = _effective_variance_fit(A_m, A_c, sA, sAc)
        c0 += b * scatter**2 / 2
        # the replicates' draws in one call: the same stream as one draw per replicate
        idx = rng.integers(0, n, (n_bootstrap, n))
        _effective_variance_bootstrap(
            A_m, A_c, sA, sAc, b, c0, 2, _BOUNDS_LO, _BOUNDS_HI, idx, boots
        )
        ok_log = A_m > 0
        x, y = np.log(A_m[ok_log]), np.log(A_c[ok_log])
    else:
        x, y = np.log(A_m), np.log(A_c)
        sx2_i = (sA / A_m) ** 2
        b, c0 = _slope(x, y, method, sx2_i.mean(), deming_ratio)
        for k in range(n_bootstrap):
            idx = rng.integers(0, n, n)
            boots[k] = _slope(x[idx], y[idx], method, sx2_i[idx].mean(), deming_ratio)
    q = [(1 - level) / 2 * 100, (1 + level) / 2 * 100]
    b_ci = tuple(np.percentile(boots[:, 0], q))
    a_ci = tuple(np.exp(np.percentile(boots[:, 1], q)))
    # c = (pi/a)^(1/b), n = 1/b per bootstrap sample; a sample with b <= 0 has no force law and
    # counts as n = +inf (c = +inf or 0), which keeps the percentiles honest
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        bb = boots[:, 0]
        n_s = np.where(bb > 0, 1.0 / np.where(bb > 0, bb, 1.0), np.inf)
        c_s = np.where(
            bb > 0, np.exp(np.clip((np.log(np.pi) - boots[:, 1]) * n_s, -700, 700)), np.inf
        )
    c_ci = tuple(np.percentile(c_s, q))
    n_ci = tuple(np.percentile(n_s, q))
    resid = y - (c0 + b * x)
    return PowerLawFit(
        float(np.exp(c0)),
        float(b),
        a_ci,
        b_ci,
        c_ci,
        n_ci,
        float(level),
        int(n),
        float(np.sqrt(np.mean(resid**2))),
        method,
        dict(
            deming_ratio=deming_ratio, n_bootstrap=n_bootstrap, seed=seed, relative_scatter=scatter
        ),
    )
