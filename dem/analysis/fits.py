"""Fits of a jamming series and of force and contact-number distributions, with intervals.

Zhang & Makse (2005) describe a series of packings compressed past the jamming point by power
laws in the distance to it: the pressure P ~ (phi - phi_c)^alpha (Eq. 13), the coordination
number Z - Z_c ~ (phi - phi_c)^beta (Eq. 14) and, for infinite friction, the stress
sigma ~ (Z - Z_c)^x (Eq. 19). Their force distributions are fitted by
P(f) = a f^lambda exp(-(1 + lambda) f) with f in units of its mean, and their contact-number
distributions by Gaussians.

Each fit returns a frozen result that carries its estimates, their confidence intervals, the
range of data it used and a sentence saying how the intervals were computed; ``as_dict()``
gives the same as plain numbers for a JSON or CSV report.

Both power-law models are linear in two of their three parameters once the third (the
threshold x_c, or the exponent beta) is fixed: ``c0 + c1 * g(x; tau)``. The least squares of
that linear pair are closed-form and are evaluated for a whole grid of tau at once, so the
fit and every profile below need no nonlinear optimiser but a 1D minimisation over tau.
Intervals are profile-likelihood intervals with the t threshold of nonlinear least squares
(Bates & Watts 1988, Sec. 6.1): the set of theta where the residual sum of squares minimised
over the other parameters stays below RSS_min (1 + t^2 / (n - p)), with p = 3 parameters and
t the (1 + confidence) / 2 quantile of Student's t with n - p degrees of freedom. Unlike
intervals from the curvature at the optimum they follow the skewed, strongly correlated
likelihood of a threshold fit with ten points.

References
----------
H. P. Zhang and H. A. Makse, Jamming transition in emulsions and granular materials,
Phys. Rev. E 72, 011301 (2005).
D. M. Bates and D. G. Watts, Nonlinear Regression Analysis and Its Applications (Wiley, 1988).
T. P. Minka, Estimating a Gamma distribution (Microsoft Research note, 2002).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import partial
from typing import Callable

import numpy as np
from scipy import optimize, special, stats

__all__ = [
    "ThresholdPowerLawFit",
    "ExcessPowerLawFit",
    "ForceDistributionFit",
    "GaussianFit",
    "threshold_power_law_fit",
    "excess_power_law_fit",
    "force_distribution_fit",
    "gaussian_fit",
]

#: Parameters of both power-law models (threshold or offset, prefactor, exponent).
N_PARAMETERS = 3
#: Threshold search: x_min - x_c from this fraction of the x range ...
THRESHOLD_NEAREST = 1e-9
#: ... to this multiple of it, unless the caller bounds it.
THRESHOLD_FARTHEST = 10.0
#: Exponent search of the excess fit, beta in [low, high].
EXCESS_EXPONENT_RANGE = (1e-3, 20.0)
#: Grid of the nonlinear parameter: fine enough that the global minimum is not missed.
GRID_POINTS = 256
#: A profile end of a linear parameter not reached within this many bracket steps (t times
#: its standard error at the fitted nonlinear parameter) is reported as open at that limit.
PROFILE_REACH = 1e4

LOG_METHOD = "profile likelihood (t-threshold), least squares on log y"
LINEAR_METHOD = "profile likelihood (t-threshold), least squares on y"


# ---------------------------------------------------------------------------------------------
# Results


def _plain(value):
    """JSON-ready copy: numpy scalars to Python numbers, tuples to lists."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


class _AsDict:
    def as_dict(self) -> dict:
        """The fields as plain floats, ints, bools, strings and lists (JSON-ready)."""
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class ThresholdPowerLawFit(_AsDict):
    """y = A (x - x_c)^e fitted by least squares on log y (paper Eqs. 13 and 19).

    Units are those of the data: x_c in units of x, A in units of y / x^e.

    Attributes
    ----------
    threshold, exponent, prefactor : float
        x_c, e and A.
    threshold_interval, exponent_interval, prefactor_interval : (2,) tuple of float
        Profile-likelihood intervals at ``confidence``, (low, high).
    threshold_interval_open, exponent_interval_open, prefactor_interval_open : (2,) bool
        Whether each end, (low, high), is not a crossing of the profile but a limit of the
        search: the data do not bound the parameter on that side within
        ``threshold_search_range`` (or, for e and A, within 1e4 t standard errors at the
        fitted x_c), and the reported end is that limit.
    threshold_at_bound : bool
        The best x_c lies at an end of ``threshold_search_range``: the data favour a
        threshold at (or beyond) the limit, and the estimates are those at the limit.
    threshold_search_range : (2,) tuple of float
        Interval of x_c that was searched; its upper end lies just below min(x).
    n_points : int
    residual_sd : float
        sqrt(RSS_min / (n - 3)) of log y: the relative scatter of y about the fit.
    x_range : (2,) tuple of float
        (min, max) of the x fitted.
    confidence : float
    method : str
    """

    threshold: float
    exponent: float
    prefactor: float
    threshold_interval: tuple[float, float]
    exponent_interval: tuple[float, float]
    prefactor_interval: tuple[float, float]
    threshold_interval_open: tuple[bool, bool]
    exponent_interval_open: tuple[bool, bool]
    prefactor_interval_open: tuple[bool, bool]
    threshold_at_bound: bool
    threshold_search_range: tuple[float, float]
    n_points: int
    residual_sd: float
    x_range: tuple[float, float]
    confidence: float
    method: str = LOG_METHOD

    def evaluate(self, x) -> np.ndarray:
        """A (x - x_c)^e; nan at x <= x_c."""
        rise = np.asarray(x, float) - self.threshold
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rise > 0, self.prefactor * np.abs(rise) ** self.exponent, np.nan)


@dataclass(frozen=True)
class ExcessPowerLawFit(_AsDict):
    """y = y_c + B (x - x_c)^beta with x_c given, fitted by least squares on y (Eq. 14).

    Attributes
    ----------
    offset, exponent, prefactor : float
        y_c (Z_c in Eq. 14), beta and B (units of y / x^beta).
    offset_interval, exponent_interval, prefactor_interval : (2,) tuple of float
        Profile-likelihood intervals at ``confidence``, (low, high); with a
        ``threshold_interval`` they are widened to cover the fits at its ends (see ``method``).
    offset_interval_open, exponent_interval_open, prefactor_interval_open : (2,) bool
        Whether each end is a limit of the search rather than a crossing of the profile
        (beta is searched in [1e-3, 20]; y_c and B up to 1e4 t standard errors at the fitted
        beta).
    threshold : float
        x_c used.
    threshold_interval : (2,) tuple of float or None
        Interval of x_c propagated into the intervals above, if one was given.
    n_points : int
    residual_sd : float
        sqrt(RSS_min / (n - 3)), in units of y.
    x_range : (2,) tuple of float
    confidence : float
    method : str
    """

    offset: float
    exponent: float
    prefactor: float
    offset_interval: tuple[float, float]
    exponent_interval: tuple[float, float]
    prefactor_interval: tuple[float, float]
    offset_interval_open: tuple[bool, bool]
    exponent_interval_open: tuple[bool, bool]
    prefactor_interval_open: tuple[bool, bool]
    threshold: float
    threshold_interval: tuple[float, float] | None
    n_points: int
    residual_sd: float
    x_range: tuple[float, float]
    confidence: float
    method: str = LINEAR_METHOD

    def evaluate(self, x) -> np.ndarray:
        """y_c + B (x - x_c)^beta; nan at x <= x_c."""
        rise = np.asarray(x, float) - self.threshold
        with np.errstate(invalid="ignore", divide="ignore"):
            power = np.where(rise > 0, np.abs(rise) ** self.exponent, np.nan)
        return self.offset + self.prefactor * power


@dataclass(frozen=True)
class ForceDistributionFit(_AsDict):
    """P(f) = a f^lambda exp(-(1 + lambda) f), f in units of its mean, by maximum likelihood.

    Attributes
    ----------
    exponent : float
        lambda; the Gamma shape is k = 1 + lambda.
    prefactor : float
        a = k^k / Gamma(k), which normalises the density.
    exponent_interval : (2,) tuple of float
        Profile-likelihood interval of lambda at ``confidence``.
    n_forces : int
        Positive forces fitted.
    confidence : float
    method : str
    """

    exponent: float
    prefactor: float
    exponent_interval: tuple[float, float]
    n_forces: int
    confidence: float
    method: str = (
        "maximum likelihood, Gamma density of mean 1 on f / <f> (zeros dropped); "
        "profile-likelihood interval (chi-square, 1 dof)"
    )

    def density(self, x) -> np.ndarray:
        """a x^lambda exp(-(1 + lambda) x) at x = f / <f> >= 0 (infinite at 0 if lambda < 0)."""
        x = np.asarray(x, float)
        k = 1.0 + self.exponent
        with np.errstate(divide="ignore", over="ignore"):
            # xlogy keeps 0^0 = 1 for an exponential (lambda = 0)
            return self.prefactor * np.exp(special.xlogy(self.exponent, x) - k * x)


@dataclass(frozen=True)
class GaussianFit(_AsDict):
    """Normal density fitted by maximum likelihood (contact-number distributions P(z)).

    Attributes
    ----------
    mean, sd : float
        Sample mean and maximum-likelihood standard deviation (divisor n).
    n : int
        Values fitted.
    """

    mean: float
    sd: float
    n: int

    def density(self, z) -> np.ndarray:
        """exp(-(z - mean)^2 / (2 sd^2)) / (sqrt(2 pi) sd); undefined for sd = 0."""
        if not self.sd > 0:
            raise ValueError("the Gaussian fit has zero width: all values are equal")
        u = (np.asarray(z, float) - self.mean) / self.sd
        return np.exp(-0.5 * u * u) / (math.sqrt(2.0 * math.pi) * self.sd)


# ---------------------------------------------------------------------------------------------
# Public fits


def threshold_power_law_fit(
    x, y, *, confidence=0.95, lowest_threshold=None
) -> ThresholdPowerLawFit:
    """Fit y = A (x - x_c)^e with the threshold x_c free, by least squares on log y.

    Multiplicative, log-normal scatter is the right model for pressures spanning decades
    (paper Eq. 13, ``threshold_power_law_fit(phi, P)`` gives phi_c and alpha) and for the
    stress against Z at mu = inf (Eq. 19, ``threshold_power_law_fit(Z, sigma)`` gives Z_c
    and x).

    Parameters
    ----------
    x : (n,) float
        Control variable (phi, or Z), n >= 4 with at least 3 distinct values.
    y : (n,) float
        Response, > 0 (e.g. pressure, Pa).
    confidence : float
        Confidence level of the intervals, in (0, 1).
    lowest_threshold : float, optional
        Lowest x_c searched; default min(x) - 10 (max(x) - min(x)). Must be below min(x).

    Returns
    -------
    ThresholdPowerLawFit

    Raises
    ------
    ValueError
        Too few points, nonpositive or nonfinite values, mismatched lengths, y the same at
        every x.

    Notes
    -----
    For fixed x_c, log y = log A + e log(x - x_c) is a straight line, so (log A, e) have
    closed-form least squares and the fit is a 1D minimisation of the residual sum of
    squares RSS(x_c) over x_c in the search range: a global grid of 256 values of
    log(min(x) - x_c) and a Brent refinement between grid neighbours. The optimum may lie at
    an end of the range (``threshold_at_bound``).

    Intervals are profile likelihood with the t threshold of nonlinear least squares
    (Bates & Watts 1988, Sec. 6.1): for a parameter theta the set where RSS minimised over
    the other two stays below RSS_min (1 + t^2 / (n - p)), p = 3, t the (1 + confidence) / 2
    quantile of Student's t with n - p degrees of freedom. Ends are roots of the profile
    found by brentq in a bracket grown outward from the estimate; an end the profile does not
    reach within the search range is reported at the limit and flagged in
    ``*_interval_open``. The interval of A comes from the profile of log A. Each interval is
    the connected set around the optimum.

    For phi, pass ``lowest_threshold`` (e.g. 0.5) when the data may not bound phi_c from
    below: the default range reaches unphysical volume fractions.

    Examples
    --------
    >>> import numpy as np
    >>> phi = 0.64 + np.logspace(-3, -1, 8)
    >>> fit = threshold_power_law_fit(phi, 2e6 * (phi - 0.64) ** 1.5)
    >>> round(fit.threshold, 6), round(fit.exponent, 6)
    (0.64, 1.5)
    """
    _check_confidence(confidence)
    x, y = _series(x, y)
    if np.any(y <= 0):
        bad = int(np.count_nonzero(y <= 0))
        raise ValueError(f"y must be positive for a fit on log y; {bad} value(s) are <= 0")
    _check_varies(y)
    x_min, x_max = float(x.min()), float(x.max())
    span = x_max - x_min
    farthest = THRESHOLD_FARTHEST * span
    if lowest_threshold is not None:
        if not lowest_threshold < x_min:
            raise ValueError(
                f"lowest_threshold = {lowest_threshold:g} must lie below min(x) = {x_min:g}"
            )
        farthest = x_min - float(lowest_threshold)
    nearest = min(THRESHOLD_NEAREST * span, 1e-3 * farthest)
    # x - x_c as (x - x_min) + (x_min - x_c): no cancellation when x_c is just below x_min
    rise = x - x_min
    grid = np.linspace(math.log(nearest), math.log(farthest), GRID_POINTS)

    def regressor(log_gap):
        return np.log(rise + np.exp(log_gap)[:, None])

    est = _separable_fit(np.log(y), regressor, grid, confidence)
    gap = [math.exp(v) for v in est.tau_interval]
    with np.errstate(over="ignore"):
        prefactor_interval = tuple(float(v) for v in np.exp(est.intercept_interval))
    return ThresholdPowerLawFit(
        threshold=x_min - math.exp(est.tau),
        exponent=est.slope,
        prefactor=math.exp(est.intercept),
        # a larger gap is a lower threshold: the ends swap
        threshold_interval=(x_min - gap[1], x_min - gap[0]),
        exponent_interval=est.slope_interval,
        prefactor_interval=prefactor_interval,
        threshold_interval_open=est.tau_open[::-1],
        exponent_interval_open=est.slope_open,
        prefactor_interval_open=est.intercept_open,
        threshold_at_bound=est.tau_at_bound,
        threshold_search_range=(x_min - farthest, x_min - nearest),
        n_points=int(x.size),
        residual_sd=est.residual_sd,
        x_range=(x_min, x_max),
        confidence=float(confidence),
    )


def excess_power_law_fit(x, y, x_c, *, x_c_interval=None, confidence=0.95) -> ExcessPowerLawFit:
    """Fit y = y_c + B (x - x_c)^beta with the threshold x_c given, by least squares on y.

    Paper Eq. 14: ``excess_power_law_fit(phi, Z, phi_c)`` gives Z_c and beta, with phi_c
    from the pressure fit; Z has additive scatter, hence least squares on y itself.

    Parameters
    ----------
    x : (n,) float
        Control variable (phi), n >= 4 with at least 3 distinct values, all above x_c.
    y : (n,) float
        Response (Z).
    x_c : float
        Threshold, < min(x).
    x_c_interval : (2,) float, optional
        Interval of x_c (e.g. ``threshold_interval`` of the pressure fit), propagated
        conservatively: the fit is repeated at each end below min(x) and every interval
        reported is the union of the intervals of those fits and of the fit at x_c.
    confidence : float
        Confidence level, in (0, 1).

    Returns
    -------
    ExcessPowerLawFit

    Raises
    ------
    ValueError
        Too few points, nonfinite values, x_c not below min(x), y the same at every x.

    Notes
    -----
    For fixed beta the model is linear in (y_c, B): closed-form least squares, profiled over
    beta on a grid of log beta in [1e-3, 20] and refined by Brent. Intervals are profile
    likelihood with the t threshold, p = 3, as in :func:`threshold_power_law_fit`. The union
    over the ends of ``x_c_interval`` assumes the fit varies monotonically with x_c; it is
    conservative, not a joint interval.

    Examples
    --------
    >>> import numpy as np
    >>> phi = 0.64 + np.logspace(-3, -1, 8)
    >>> fit = excess_power_law_fit(phi, 6.0 + 8.0 * (phi - 0.64) ** 0.5, 0.64)
    >>> round(fit.offset, 6), round(fit.exponent, 6)
    (6.0, 0.5)
    """
    _check_confidence(confidence)
    x, y = _series(x, y)
    _check_varies(y)
    x_c = float(x_c)
    if not (math.isfinite(x_c) and x_c < x.min()):
        raise ValueError(f"x_c = {x_c:g} must be finite and below min(x) = {x.min():g}")
    ends = []
    if x_c_interval is not None:
        low, high = (float(v) for v in x_c_interval)
        if not (math.isfinite(low) and math.isfinite(high) and low <= x_c <= high):
            raise ValueError(f"x_c_interval ({low:g}, {high:g}) must be finite and hold x_c")
        ends = [v for v in (low, high) if v < x.min() and v != x_c]
    fits = [_excess_at(x, y, threshold, confidence) for threshold in [x_c, *ends]]
    est = fits[0]
    method = LINEAR_METHOD
    if x_c_interval is not None:
        skipped = 2 - len(ends)
        method += (
            f"; x_c uncertainty propagated: intervals are the union over x_c and the"
            f" {len(ends)} end(s) of x_c_interval below min(x)"
            + (
                f" ({skipped} end(s) at or above min(x), or equal to x_c, not refitted)"
                if skipped
                else ""
            )
        )
    offset, offset_open = _union(
        [f.intercept_interval for f in fits], [f.intercept_open for f in fits]
    )
    prefactor, prefactor_open = _union(
        [f.slope_interval for f in fits], [f.slope_open for f in fits]
    )
    log_exponent, exponent_open = _union([f.tau_interval for f in fits], [f.tau_open for f in fits])
    return ExcessPowerLawFit(
        offset=est.intercept,
        exponent=math.exp(est.tau),
        prefactor=est.slope,
        offset_interval=offset,
        exponent_interval=(math.exp(log_exponent[0]), math.exp(log_exponent[1])),
        prefactor_interval=prefactor,
        offset_interval_open=offset_open,
        exponent_interval_open=exponent_open,
        prefactor_interval_open=prefactor_open,
        threshold=x_c,
        threshold_interval=None if x_c_interval is None else (low, high),
        n_points=int(x.size),
        residual_sd=est.residual_sd,
        x_range=(float(x.min()), float(x.max())),
        confidence=float(confidence),
        method=method,
    )


def force_distribution_fit(forces, *, confidence=0.95) -> ForceDistributionFit:
    """Fit P(f) = a f^lambda exp(-(1 + lambda) f) to forces in units of their mean.

    That density is a Gamma density of shape k = 1 + lambda and mean 1, so a = k^k / Gamma(k)
    and lambda follows from the maximum-likelihood shape.

    Parameters
    ----------
    forces : (M,) float
        Force magnitudes (N, or already divided by their mean), >= 0; zeros are dropped and
        the rest divided by their mean, so :meth:`ForceDistributionFit.density` is in units
        of the mean positive force. At least 10 positive forces.
    confidence : float
        Confidence level of the interval, in (0, 1).

    Returns
    -------
    ForceDistributionFit

    Raises
    ------
    ValueError
        Fewer than 10 positive forces, negative or nonfinite forces, all forces equal.

    Notes
    -----
    With x = f / <f> (so mean x = 1) the log-likelihood per force is
    k log k - log Gamma(k) + (k - 1) log x - k x, maximal where
    log k - digamma(k) = log(mean x) - mean(log x) (Minka 2002). The same function is the
    profile likelihood of k for a Gamma density of free scale (the scale's maximum at fixed k
    is <f> / k), so the normalisation by the sample mean costs nothing. The interval is where
    twice the log-likelihood lies within the chi-square (1 dof) quantile of its maximum.

    Examples
    --------
    >>> import numpy as np
    >>> f = np.random.default_rng(0).gamma(2.0, 1.0, 20000)
    >>> fit = force_distribution_fit(f)
    >>> bool(fit.exponent_interval[0] < 1.0 < fit.exponent_interval[1])
    True
    """
    _check_confidence(confidence)
    f = np.asarray(forces, float).ravel()
    if not np.all(np.isfinite(f)):
        raise ValueError("forces must be finite")
    if np.any(f < 0):
        raise ValueError("forces must be magnitudes >= 0; got negative values")
    f = f[f > 0]
    if f.size < 10:
        raise ValueError(f"need at least 10 positive forces to fit P(f); got {f.size}")
    log_x = np.log(f / f.mean())
    mean_log_x = float(np.mean(log_x))
    if not -mean_log_x > 0:
        raise ValueError("all positive forces are equal: the shape of P(f) is unbounded")
    n = f.size

    def log_likelihood(log_k):
        k = math.exp(log_k)
        return n * (k * log_k - special.gammaln(k) + (k - 1.0) * mean_log_x - k)

    log_k = _gamma_log_shape(-mean_log_x)
    k = math.exp(log_k)
    best = log_likelihood(log_k)
    target = float(stats.chi2.ppf(confidence, 1))

    def deviance(log_k_trial):
        return 2.0 * (best - log_likelihood(log_k_trial))

    # bracket step: twice the standard error of log k from the Fisher information
    # n (trigamma(k) - 1/k), positive for every k > 0
    step = 2.0 / (k * math.sqrt(n * (special.polygamma(1, k) - 1.0 / k)))
    # log k keeps k > 0; the likelihood falls to -inf at both k -> 0 and k -> inf
    low, _ = _interval_end(deviance, log_k, step, log_k - 50.0, target)
    high, _ = _interval_end(deviance, log_k, step, log_k + 50.0, target)
    return ForceDistributionFit(
        exponent=k - 1.0,
        prefactor=math.exp(k * log_k - special.gammaln(k)),
        exponent_interval=(math.exp(low) - 1.0, math.exp(high) - 1.0),
        n_forces=int(n),
        confidence=float(confidence),
    )


def gaussian_fit(values) -> GaussianFit:
    """Fit a normal density by maximum likelihood: sample mean and sd with divisor n.

    Parameters
    ----------
    values : (n,) float
        E.g. contact numbers z of the particles with at least one contact (floaters
        excluded, paper Figs. 12, 13); n >= 2.

    Returns
    -------
    GaussianFit
        sd may be 0 (all values equal); its ``density`` then raises.

    Raises
    ------
    ValueError
        Fewer than 2 values, or nonfinite values.
    """
    v = np.asarray(values, float).ravel()
    if v.size < 2:
        raise ValueError(f"need at least 2 values to fit a Gaussian; got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError("values must be finite")
    return GaussianFit(mean=float(v.mean()), sd=float(v.std()), n=int(v.size))


# ---------------------------------------------------------------------------------------------
# Input checks


def _check_confidence(confidence):
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} must lie in (0, 1)")


def _check_varies(y):
    # a constant y fits every threshold (or exponent) exactly: the residuals vanish, the
    # profile-likelihood intervals collapse to points and would read as certainties
    if np.all(y == y[0]):
        raise ValueError(
            f"y = {y[0]:g} at every x: no power law in x to fit (the threshold and the "
            "exponent are undetermined)"
        )


def _series(x, y):
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be 1D of one length; got shapes {x.shape}, {y.shape}")
    if x.size < N_PARAMETERS + 1:
        raise ValueError(
            f"need at least {N_PARAMETERS + 1} points to fit {N_PARAMETERS} parameters with "
            f"an interval; got {x.size}"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x and y must be finite")
    if np.unique(x).size < N_PARAMETERS:
        raise ValueError(f"need at least {N_PARAMETERS} distinct x values")
    return x, y


# ---------------------------------------------------------------------------------------------
# Separable least squares: y = c0 + c1 g(x; tau), closed form in (c0, c1), profiled over tau


@dataclass(frozen=True)
class _Separable:
    """Estimates and intervals of the intercept c0, slope c1 and nonlinear parameter tau."""

    tau: float
    slope: float
    intercept: float
    tau_interval: tuple[float, float]
    slope_interval: tuple[float, float]
    intercept_interval: tuple[float, float]
    tau_open: tuple[bool, bool]
    slope_open: tuple[bool, bool]
    intercept_open: tuple[bool, bool]
    tau_at_bound: bool
    residual_sd: float


def _line_fit(response, design):
    """Least squares of response (n,) on c0 + c1 design[i], for each row of design (m, n).

    Returns (rss, c1, c0), each (m,). Residuals are formed explicitly rather than as
    Syy - Sxy^2 / Sxx, whose cancellation would floor the RSS of noise-free data at
    eps * Syy and blur the optimum.
    """
    g = design - design.mean(axis=1, keepdims=True)
    r = response - response.mean()
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        slope = (g @ r) / np.einsum("ij,ij->i", g, g)
        res = r - slope[:, None] * g
        rss = np.einsum("ij,ij->i", res, res)
    intercept = response.mean() - slope * design.mean(axis=1)
    return _finite(rss), slope, intercept


def _rss_at_slope(response, design, slope):
    """RSS minimised over c0 with c1 fixed, for each row of design (m, n)."""
    with np.errstate(invalid="ignore", over="ignore"):
        res = response - slope * design
        res -= res.mean(axis=1, keepdims=True)
        return _finite(np.einsum("ij,ij->i", res, res))


def _rss_at_intercept(response, design, intercept):
    """RSS minimised over c1 with c0 fixed (a line through (0, c0)), per row of design."""
    r = response - intercept
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        slope = (design @ r) / np.einsum("ij,ij->i", design, design)
        res = r - slope[:, None] * design
        return _finite(np.einsum("ij,ij->i", res, res))


def _finite(values):
    return np.where(np.isfinite(values), values, np.inf)


class _GridSums:
    """Sums of each row g of a design (m, n) with a centred response r, for O(m) RSS.

    Used only to locate the best grid row: the sum forms cancel to ~eps * sum(r^2), harmless
    for picking a row, and the value at the row is then recomputed from residuals.
    """

    def __init__(self, centred_response, design):
        with np.errstate(invalid="ignore", over="ignore"):
            self.n = design.shape[1]
            self.sg = design.sum(axis=1)
            self.sgg = np.einsum("ij,ij->i", design, design)
            self.sgr = design @ centred_response
            self.srr = float(centred_response @ centred_response)

    def free(self):
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return _finite(self.srr - self.sgr**2 / (self.sgg - self.sg**2 / self.n))

    def at_slope(self, slope):
        with np.errstate(invalid="ignore", over="ignore"):
            return _finite(
                self.srr - 2.0 * slope * self.sgr + slope**2 * (self.sgg - self.sg**2 / self.n)
            )

    def at_intercept(self, centred_intercept):
        c = centred_intercept
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return _finite(self.srr + self.n * c * c - (self.sgr - c * self.sg) ** 2 / self.sgg)


def _grid_minimum(rss, design, grid, grid_values):
    """Global minimum over tau of rss(design(tau)), given approximate values on the grid.

    The best grid point, a 21-point zoom between its neighbours with exact residuals, and
    the minimum of a parabola through the best three. Returns (rss_min, on_edge): on_edge
    when the minimum sits at an end of the grid, where the search range cuts the profile.
    """
    k = int(np.argmin(grid_values))
    sub = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)], 21)
    values = rss(design(sub))
    j = int(np.argmin(values))
    best_tau, best = sub[j], values[j]
    if 0 < j < sub.size - 1:
        v0, v1, v2 = values[j - 1 : j + 2]
        curvature = v0 - 2.0 * v1 + v2
        if curvature > 0:
            # the parabola's own minimum: exact to O(spacing^3), one evaluation fewer
            best = min(best, v1 - 0.125 * (v0 - v2) ** 2 / curvature)
    on_edge = best_tau <= grid[0] or best_tau >= grid[-1]
    return float(best), bool(on_edge)


def _interval_end(deviation: Callable[[float], float], start, step, limit, target):
    """Where deviation(theta) reaches target, going from start towards limit.

    deviation is the profile minus its minimum (RSS - RSS_min, or twice the drop of the
    log-likelihood), 0 at start. The root is sought in sqrt(deviation) - sqrt(target), the
    profile t statistic of Bates & Watts, which is nearly linear in theta: the bracket grows
    by the factor that linear extrapolation predicts (between 1.5 and 10) and brentq
    finishes inside it, to 1e-6 of the first step.

    Returns (end, open): open when the limit is reached below target. With target <= 0
    (noise-free data: the level equals RSS_min) the interval has zero width.
    """
    if not target > 0:
        return float(start), False
    root_target = math.sqrt(target)
    seen = {}

    def f(theta):
        if theta not in seen:
            seen[theta] = math.sqrt(max(deviation(theta), 0.0)) - root_target
        return seen[theta]

    if not f(start) < 0:
        return float(start), False
    direction = 1.0 if limit > start else -1.0
    inner, distance = start, step
    while True:
        outer = start + direction * distance
        if (outer - limit) * direction >= 0:
            outer = limit
        if f(outer) > 0:
            root = optimize.brentq(f, inner, outer, xtol=1e-6 * step, rtol=1e-12)
            return float(root), False
        if outer == limit:
            return float(limit), True
        inner = outer
        reached = f(outer) + root_target
        grow = 1.2 * root_target / reached if reached > 0 else 10.0
        distance *= min(max(grow, 1.5), 10.0)


def _separable_fit(response, regressor, grid, confidence) -> _Separable:
    """Fit response ~ c0 + c1 regressor(tau), tau on grid, with profile intervals of all three.

    regressor maps tau (m,) to the design (m, n).
    """
    n = response.size
    response_mean = float(response.mean())
    centred = response - response_mean
    grid_design = regressor(grid)
    sums = _GridSums(centred, grid_design)
    k = int(np.argmin(sums.free()))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    center = grid[k]

    def rss_at_tau(tau):
        # one row of _line_fit without its 2D bookkeeping: this is the hot scalar call
        g = regressor(np.array([tau]))[0]
        g = g - g.mean()
        res = centred - (g @ centred) / (g @ g) * g
        rss = float(res @ res)
        return rss if math.isfinite(rss) else math.inf

    # Brent in tau - center, so its relative tolerance acts on a small number
    polish = optimize.minimize_scalar(
        lambda s: rss_at_tau(center + s),
        bounds=(lo - center, hi - center),
        method="bounded",
        options={"xatol": 1e-12},
    )
    tau = center + polish.x if polish.fun < rss_at_tau(center) else center
    rss_min, slope, intercept = (
        float(v[0]) for v in _line_fit(response, regressor(np.array([tau])))
    )
    tau_at_bound = bool(k in (0, grid.size - 1) and min(tau - grid[0], grid[-1] - tau) < 1e-6)

    dof = n - N_PARAMETERS
    t = float(stats.t.ppf(0.5 * (1.0 + confidence), dof))
    target = rss_min * t * t / dof  # level - RSS_min, level = RSS_min (1 + t^2 / (n - p))

    # tau: the profile is RSS(tau) itself, bounded by the grid
    step = grid[1] - grid[0]
    tau_ends = [
        _interval_end(lambda s: rss_at_tau(s) - rss_min, tau, step, limit, target)
        for limit in (grid[0], grid[-1])
    ]

    # bracket steps for c1 and c0: t times their standard errors at fixed tau
    g = regressor(np.array([tau]))[0]
    sxx = float(np.sum((g - g.mean()) ** 2))
    sd2 = rss_min / dof
    slope_step = t * _scale(math.sqrt(sd2 / sxx), slope)
    intercept_step = t * _scale(math.sqrt(sd2 * (1.0 / n + g.mean() ** 2 / sxx)), intercept)

    def slope_profile(c1):
        rss = partial(_rss_at_slope, response, slope=c1)
        return _grid_minimum(rss, regressor, grid, sums.at_slope(c1))

    def intercept_profile(c0):
        rss = partial(_rss_at_intercept, response, intercept=c0)
        return _grid_minimum(rss, regressor, grid, sums.at_intercept(c0 - response_mean))

    def ends(profile, estimate, step):
        out = []
        for direction in (-1.0, 1.0):
            end, at_limit = _interval_end(
                lambda v: profile(v)[0] - rss_min,
                estimate,
                step,
                estimate + direction * PROFILE_REACH * step,
                target,
            )
            # a crossing where the inner tau is at its search limit is a cut, not a bound
            out.append((end, at_limit or (end != estimate and profile(end)[1])))
        return out

    slope_ends = ends(slope_profile, slope, slope_step)
    intercept_ends = ends(intercept_profile, intercept, intercept_step)
    return _Separable(
        tau=float(tau),
        slope=slope,
        intercept=intercept,
        tau_interval=(tau_ends[0][0], tau_ends[1][0]),
        slope_interval=(slope_ends[0][0], slope_ends[1][0]),
        intercept_interval=(intercept_ends[0][0], intercept_ends[1][0]),
        tau_open=(tau_ends[0][1], tau_ends[1][1]),
        slope_open=(slope_ends[0][1], slope_ends[1][1]),
        intercept_open=(intercept_ends[0][1], intercept_ends[1][1]),
        tau_at_bound=tau_at_bound,
        residual_sd=math.sqrt(sd2),
    )


def _scale(standard_error, estimate):
    # noise-free data have a zero standard error; keep the bracket step positive
    return max(standard_error, 1e-9 * max(abs(estimate), 1.0))


def _excess_at(x, y, x_c, confidence) -> _Separable:
    """Separable fit of y = y_c + B (x - x_c)^beta at one x_c, tau = log beta."""
    log_rise = np.log(x - x_c)
    low, high = EXCESS_EXPONENT_RANGE
    grid = np.linspace(math.log(low), math.log(high), GRID_POINTS)

    def regressor(log_beta):
        with np.errstate(over="ignore"):
            return np.exp(np.exp(np.asarray(log_beta, float))[:, None] * log_rise)

    return _separable_fit(y, regressor, grid, confidence)


def _union(intervals, opens):
    """Smallest interval holding all intervals, each end flagged open if a source was."""
    lows = [iv[0] for iv in intervals]
    highs = [iv[1] for iv in intervals]
    low, high = min(lows), max(highs)
    low_open = any(o[0] for iv, o in zip(intervals, opens) if iv[0] == low)
    high_open = any(o[1] for iv, o in zip(intervals, opens) if iv[1] == high)
    return (float(low), float(high)), (low_open, high_open)


def _gamma_log_shape(s):
    """log k solving log k - digamma(k) = s > 0, the Gamma shape MLE (Minka 2002)."""
    # Minka's closed-form start is within a few per cent; the root is bracketed around it
    k0 = (3.0 - s + math.sqrt((s - 3.0) ** 2 + 24.0 * s)) / (12.0 * s)

    def h(log_k):
        k = math.exp(log_k)
        return log_k - special.digamma(k) - s

    lo, hi = math.log(k0) - 1.0, math.log(k0) + 1.0
    while h(lo) < 0:  # h decreases with k
        lo -= 1.0
    while h(hi) > 0:
        hi += 1.0
    return optimize.brentq(h, lo, hi, xtol=1e-14, rtol=1e-13)
