"""Fits of a jamming series (Zhang & Makse 2005, Eqs. 13, 14, 19) and of P(f), P(z).

References the checks use: planted parameters of synthetic series (noise-free: recovered to
rounding; noisy: 95 % intervals cover them in ~95 % of seeded repeats), independent
minimisers (numpy.polyfit, scipy Nelder-Mead) for the profile level at the interval ends,
and scipy.stats densities for the distribution fits.
"""

import json
import math

import numpy as np
import pytest
from scipy import integrate, optimize, special, stats

from dem.analysis import fits

REPEATS = 300
#: Coverage of a 95 % interval estimated from 300 repeats has sd 0.013.
COVERAGE = (0.90, 0.985)


def _covers(interval, truth):
    return interval[0] <= truth <= interval[1]


def _level(rss_min, n, confidence=0.95):
    t = stats.t.ppf(0.5 * (1 + confidence), n - 3)
    return rss_min * (1 + t * t / (n - 3))


# --- threshold fit: P = A (phi - phi_c)^alpha, Eq. 13 -----------------------------------------


@pytest.mark.parametrize("alpha", [1.0, 1.28, 1.5])
@pytest.mark.parametrize("phi_c", [0.58, 0.64])
def test_threshold_fit_recovers_planted_noise_free_power_law(alpha, phi_c):
    """Noise-free P = A (phi - phi_c)^alpha: phi_c, alpha, A recovered to 1e-6 relative."""
    phi = phi_c + np.logspace(-4, -1, 10)
    prefactor = 2.5e5  # Pa
    fit = fits.threshold_power_law_fit(phi, prefactor * (phi - phi_c) ** alpha)
    assert fit.threshold == pytest.approx(phi_c, rel=1e-6)
    assert fit.exponent == pytest.approx(alpha, rel=1e-6)
    assert fit.prefactor == pytest.approx(prefactor, rel=1e-6)
    assert not fit.threshold_at_bound
    assert fit.n_points == 10 and fit.x_range == (phi.min(), phi.max())
    assert fit.method == "profile likelihood (t-threshold), least squares on log y"


def test_threshold_fit_intervals_cover_planted_values_near_95_percent():
    """Log-normal noise (sd 0.05), 10 points, phi - phi_c in [1e-3, 1e-1]: the profile
    intervals of phi_c and alpha cover the planted values in ~95 % of 300 seeded repeats."""
    rng = np.random.default_rng(20050701)
    phi_c, alpha, prefactor = 0.64, 1.5, 1e6
    phi = phi_c + np.logspace(-3, -1, 10)
    clean = prefactor * (phi - phi_c) ** alpha
    hits = np.zeros(3)
    for _ in range(REPEATS):
        fit = fits.threshold_power_law_fit(phi, clean * np.exp(0.05 * rng.standard_normal(10)))
        hits += [
            _covers(fit.threshold_interval, phi_c),
            _covers(fit.exponent_interval, alpha),
            _covers(fit.prefactor_interval, prefactor),
        ]
    coverage = hits / REPEATS
    assert COVERAGE[0] <= coverage[0] <= COVERAGE[1], coverage
    assert COVERAGE[0] <= coverage[1] <= COVERAGE[1], coverage


def test_threshold_interval_ends_sit_on_the_profile_level():
    """At each end of the phi_c and alpha intervals the RSS minimised over the other
    parameters, by independent minimisers, equals RSS_min (1 + t^2 / (n - 3))."""
    rng = np.random.default_rng(7)
    phi = 0.64 + np.logspace(-3, -1, 10)
    log_p = np.log(1e6 * (phi - 0.64) ** 1.5) + 0.05 * rng.standard_normal(10)
    fit = fits.threshold_power_law_fit(phi, np.exp(log_p))
    level = _level(fit.residual_sd**2 * (10 - 3), 10)
    for phi_c in fit.threshold_interval:
        # fixed phi_c: a straight line in log-log, fitted by numpy
        u = np.log(phi - phi_c)
        residual = log_p - np.polyval(np.polyfit(u, log_p, 1), u)
        assert residual @ residual == pytest.approx(level, rel=1e-5)
    for alpha in fit.exponent_interval:
        # fixed alpha: Nelder-Mead over (log(min phi - phi_c), log A)
        def rss(p, alpha=alpha):
            r = log_p - p[1] - alpha * np.log(phi - phi.min() + np.exp(p[0]))
            return r @ r

        start = [math.log(phi.min() - fit.threshold), math.log(fit.prefactor)]
        best = optimize.minimize(
            rss, start, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14}
        )
        assert best.fun == pytest.approx(level, rel=1e-4)


def test_threshold_fit_flags_a_threshold_the_data_do_not_bound():
    """Exponential data (x_c -> -inf): the best x_c sits at the search limit and the lower
    end of its interval is reported open at that limit, not as a number."""
    rng = np.random.default_rng(3)
    x = np.linspace(0.60, 0.70, 8)
    fit = fits.threshold_power_law_fit(x, np.exp(30 * x + 0.01 * rng.standard_normal(8)))
    assert fit.threshold_at_bound
    assert fit.threshold_interval_open[0]
    assert fit.threshold_interval[0] == pytest.approx(fit.threshold_search_range[0])


def test_stress_against_coordination_number_eq19():
    """mu = inf, Eq. 19: sigma = A (Z - Z_c)^x with Z_c = 3.98, x = 3.69 (the paper's values)
    recovered from Z (threshold free), noise-free and within the intervals with noise."""
    z_c, exponent = 3.98, 3.69
    z = z_c + np.logspace(-2, 0.3, 12)
    stress = 4e4 * (z - z_c) ** exponent  # Pa
    fit = fits.threshold_power_law_fit(z, stress)
    assert fit.threshold == pytest.approx(z_c, rel=1e-6)
    assert fit.exponent == pytest.approx(exponent, rel=1e-6)
    noisy = fits.threshold_power_law_fit(
        z, stress * np.exp(0.05 * np.random.default_rng(19).standard_normal(z.size))
    )
    assert _covers(noisy.threshold_interval, z_c)
    assert _covers(noisy.exponent_interval, exponent)


# --- excess fit: Z = Z_c + B (phi - phi_c)^beta, Eq. 14 ---------------------------------------


def test_excess_fit_recovers_planted_noise_free_coordination_number():
    """Noise-free Z = 6 + 9 (phi - phi_c)^0.5 with phi_c given: Z_c, beta, B to 1e-6."""
    phi = 0.64 + np.logspace(-4, -1, 10)
    fit = fits.excess_power_law_fit(phi, 6.0 + 9.0 * (phi - 0.64) ** 0.5, 0.64)
    assert fit.offset == pytest.approx(6.0, rel=1e-6)
    assert fit.exponent == pytest.approx(0.5, rel=1e-6)
    assert fit.prefactor == pytest.approx(9.0, rel=1e-6)
    assert fit.threshold == 0.64 and fit.threshold_interval is None


def test_excess_fit_intervals_cover_planted_values_near_95_percent():
    """Additive noise sd 0.02 on Z, phi_c exact: the intervals of Z_c and beta cover the
    planted 6 and 0.5 in ~95 % of 300 seeded repeats."""
    rng = np.random.default_rng(20050702)
    phi = 0.64 + np.logspace(-3, -1, 10)
    clean = 6.0 + 9.0 * (phi - 0.64) ** 0.5
    hits = np.zeros(2)
    for _ in range(REPEATS):
        fit = fits.excess_power_law_fit(phi, clean + 0.02 * rng.standard_normal(10), 0.64)
        hits += [_covers(fit.offset_interval, 6.0), _covers(fit.exponent_interval, 0.5)]
    coverage = hits / REPEATS
    assert COVERAGE[0] <= coverage[0] <= COVERAGE[1], coverage
    assert COVERAGE[0] <= coverage[1] <= COVERAGE[1], coverage


def test_excess_fit_propagates_the_threshold_interval():
    """With the pressure fit's phi_c interval the intervals are unions of the fits at its
    ends: never narrower than with phi_c taken as exact."""
    rng = np.random.default_rng(11)
    phi = 0.64 + np.logspace(-3, -1, 10)
    z = 6.0 + 9.0 * (phi - 0.64) ** 0.5 + 0.02 * rng.standard_normal(10)
    exact = fits.excess_power_law_fit(phi, z, 0.64)
    wide = fits.excess_power_law_fit(phi, z, 0.64, x_c_interval=(0.6395, 0.6405))
    for name in ("offset_interval", "exponent_interval", "prefactor_interval"):
        low, high = getattr(wide, name)
        assert low <= getattr(exact, name)[0] and high >= getattr(exact, name)[1]
    assert wide.offset_interval[1] - wide.offset_interval[0] > (
        exact.offset_interval[1] - exact.offset_interval[0]
    )
    assert wide.offset == exact.offset and "propagated" in wide.method


# --- distributions ----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [1.5, 3.0])
def test_force_fit_recovers_gamma_shape(shape):
    """Gamma(k) forces of arbitrary scale: lambda = k - 1 inside its 95 % interval,
    a = k^k / Gamma(k), and the density equals scipy's Gamma(k, scale 1/k) pdf."""
    forces = np.random.default_rng(int(10 * shape)).gamma(shape, 2.7e-3, 5000)  # N
    fit = fits.force_distribution_fit(forces)
    assert _covers(fit.exponent_interval, shape - 1.0)
    assert fit.exponent == pytest.approx(shape - 1.0, abs=0.15)
    k = 1.0 + fit.exponent
    assert fit.prefactor == pytest.approx(k**k / special.gamma(k), rel=1e-12)
    x = np.linspace(0.05, 5.0, 50)
    assert fit.density(x) == pytest.approx(stats.gamma.pdf(x, k, scale=1.0 / k), rel=1e-10)
    assert integrate.quad(fit.density, 0, np.inf)[0] == pytest.approx(1.0, rel=1e-8)
    assert fit.n_forces == 5000


def test_force_fit_interval_covers_planted_lambda_near_95_percent():
    """200 Gamma(k = 2) forces per packing: the profile-likelihood interval of lambda covers
    lambda = 1 in ~95 % of 300 seeded repeats."""
    rng = np.random.default_rng(20050703)
    hits = sum(
        _covers(fits.force_distribution_fit(rng.gamma(2.0, 1.0, 200)).exponent_interval, 1.0)
        for _ in range(REPEATS)
    )
    assert COVERAGE[0] <= hits / REPEATS <= COVERAGE[1], hits / REPEATS


def test_force_fit_of_exponential_forces_has_lambda_near_zero():
    """Exponential forces (the q-model's mean-field limit): lambda ~ 0; zeros are dropped."""
    forces = np.concatenate([np.random.default_rng(0).exponential(1.0, 5000), np.zeros(40)])
    fit = fits.force_distribution_fit(forces)
    assert _covers(fit.exponent_interval, 0.0)
    assert abs(fit.exponent) < 0.05
    assert fit.n_forces == 5000
    assert fit.prefactor == pytest.approx(1.0, abs=0.05)  # a = k^k / Gamma(k) = 1 at k = 1


def test_gaussian_fit_is_the_maximum_likelihood_normal():
    """Mean and sd (divisor n) of the values; density equals scipy.stats.norm."""
    z = np.random.default_rng(2).integers(3, 10, 800).astype(float)
    fit = fits.gaussian_fit(z)
    assert fit.mean == pytest.approx(z.mean()) and fit.sd == pytest.approx(z.std(ddof=0))
    assert fit.n == 800
    grid = np.linspace(0, 12, 25)
    assert fit.density(grid) == pytest.approx(stats.norm.pdf(grid, z.mean(), z.std()))


# --- reports and bad input --------------------------------------------------------------------


def test_results_are_json_ready():
    phi = 0.64 + np.logspace(-3, -1, 8)
    results = [
        fits.threshold_power_law_fit(phi, (phi - 0.64) ** 1.5),
        fits.excess_power_law_fit(phi, 6 + (phi - 0.64) ** 0.5, 0.64, x_c_interval=(0.63, 0.64)),
        fits.force_distribution_fit(np.random.default_rng(0).gamma(2.0, 1.0, 100)),
        fits.gaussian_fit([5.0, 6.0, 7.0]),
    ]
    for result in results:
        d = result.as_dict()
        assert json.loads(json.dumps(d)) == d


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: fits.threshold_power_law_fit([1, 2, 3], [1, 2, 3]), "at least 4 points"),
        (lambda: fits.threshold_power_law_fit([1, 2, 3, 4], [1, 2, 0, 4]), "positive"),
        (lambda: fits.threshold_power_law_fit([1, 2, 3, 4], [1, 2, 3]), "one length"),
        (lambda: fits.threshold_power_law_fit([1, 1, 2, 2], [1, 2, 3, 4]), "distinct"),
        (lambda: fits.excess_power_law_fit([1, 2, 3], [1, 2, 3], 0.5), "at least 4 points"),
        (lambda: fits.excess_power_law_fit([1, 2, 3, 4], [1, 2, 3, 4], 1.0), "below min"),
        (lambda: fits.force_distribution_fit(np.r_[np.ones(9), np.zeros(5)]), "10 positive"),
        (lambda: fits.force_distribution_fit([-1.0] + [1.0] * 20), "negative"),
        (lambda: fits.force_distribution_fit(np.ones(20)), "equal"),
        (lambda: fits.gaussian_fit([6.0]), "at least 2"),
        (lambda: fits.threshold_power_law_fit([1, 2, 3, 4], [1, 2, 3, 4], confidence=95), "(0, 1)"),
    ],
)
def test_bad_input_is_refused_with_the_reason(call, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        call()
