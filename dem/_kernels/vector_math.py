"""x**p over a block of positive doubles, for the force laws' non-integer exponents.

numba's ``**`` calls libm's scalar ``pow`` (25 ns here), and pip's llvmlite has no vector
``pow``. The exponent p of a law is fixed, so its powers are tabulated once
(:func:`power_table`) and each x**p costs two table reads and a short series:

    x = 2^e m0 (1 + t),   x^p = 2^(e p) * m0^p * (1 + t)^p,

with m0 the centre of one of 2^8 intervals of the mantissa [1, 2), so |t| < 2^-9, and
(1 + t)^p by its binomial series to t^6 (truncation below 1e-20). 2^(e p) for every
exponent e and m0^p for every interval are computed in extended precision and rounded
once, so the result carries three roundings: relative error below 1e-15 (tested
against 80-bit ``numpy.power``), against 2e-14 of the exp(p ln x) series this replaced at
a third of its cost. Normal doubles x only (R xi in m^2 never comes near the subnormals),
with x^p itself a normal double.
"""

import functools
from decimal import Decimal, localcontext

import numpy as np
from numba import njit

# Fused multiply-adds and reciprocals for all kernels, but no assumption that values are
# finite: mu = inf must stay infinite, and a non-finite state must show as such to the
# blow-up checks.
FAST = {"contract", "arcp", "nsz"}

MANTISSA_BITS = 8
_EXPONENTS = 2048  # values of the biased exponent field
_SERIES = 6  # binomial coefficients p, p(p-1)/2, ... of (1 + t)^p
_INTERVALS = 1 << MANTISSA_BITS
# layout of a power table: 2^(e p) by biased exponent, the series coefficients, then for
# each mantissa interval (m0^p, 1/m0, m0)
_COEFFICIENTS = _EXPONENTS
_MANTISSAS = _EXPONENTS + _SERIES
TABLE_SIZE = _MANTISSAS + 3 * _INTERVALS
NO_TABLE = np.zeros(TABLE_SIZE)  # stands in for laws without a power (linear, Hertz)
NO_TABLE.flags.writeable = False


@functools.lru_cache(maxsize=16)
def power_table(p):
    """The table of x**p for :func:`power_block`, for a fixed exponent ``p`` (read-only)."""
    p = float(p)
    table = np.empty(TABLE_SIZE)
    biased = np.arange(_EXPONENTS)
    with np.errstate(over="ignore", under="ignore"):
        table[:_EXPONENTS] = _exact_powers(2.0, (biased - 1023).astype(float), p)
    # zero and subnormals give 0: the force multiplies the power by the overlap, and for
    # the laws' p > -1 that product underflows to 0 anyway, whereas NaN here made the force
    # of a pair that touches by the squared-distance test with an overlap rounded to 0 NaN
    # (a study's emulsion packing blew up so, while unjamming); inf and nan stay outside
    table[0] = 0.0
    table[_EXPONENTS - 1] = np.nan
    coefficient = 1.0
    for k in range(_SERIES):
        coefficient *= (p - k) / (k + 1)  # the series' own terms are far below its rounding
        table[_COEFFICIENTS + k] = coefficient
    m0 = 1.0 + (np.arange(_INTERVALS) + 0.5) / _INTERVALS  # exact in binary
    rows = table[_MANTISSAS:].reshape(_INTERVALS, 3)
    rows[:, 0] = _exact_powers(m0, 1.0, p)
    rows[:, 1] = 1.0 / m0
    rows[:, 2] = m0
    table.flags.writeable = False
    return table


def _exact_powers(base, scale, p):
    """base ** (scale * p) rounded once to double (base, scale: doubles or arrays).

    In 80-bit long double the product scale * p of an exponent of at most 11 bits and a
    53-bit p is exact and ``pow`` is good to an ulp of 64 bits; where long double is plain
    double (some ARM platforms) 40-digit decimal arithmetic does it, 50 times slower.
    """
    base, scale = np.broadcast_arrays(np.asarray(base, float), np.asarray(scale, float))
    if np.finfo(np.longdouble).nmant >= 63:
        wide = np.power(base.astype(np.longdouble), scale.astype(np.longdouble) * np.longdouble(p))
        return wide.astype(float)
    with localcontext() as ctx:
        ctx.prec = 40
        pairs = zip(base.ravel(), scale.ravel())
        out = [float(Decimal(b) ** (Decimal(s) * Decimal(p))) for b, s in pairs]
    return np.array(out).reshape(base.shape)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def power_block(x, table, out, m, mantissa):
    """out[:m] = x[:m] ** p for x >= 0 (0 for zero and subnormal x, see
    :func:`power_table`), with ``table = power_table(p)``; ``mantissa``: float64 scratch of
    size >= m."""
    bits = x.view(np.int64)
    mantissa_bits = mantissa.view(np.int64)
    for c in range(m):
        mantissa_bits[c] = (bits[c] & 0x000FFFFFFFFFFFFF) | 0x3FF0000000000000
    c1 = table[_COEFFICIENTS]
    c2 = table[_COEFFICIENTS + 1]
    c3 = table[_COEFFICIENTS + 2]
    c4 = table[_COEFFICIENTS + 3]
    c5 = table[_COEFFICIENTS + 4]
    c6 = table[_COEFFICIENTS + 5]
    for c in range(m):
        b = bits[c]
        # unsigned indices spare numba's negative-index wraparound
        e = np.uint64((b >> 52) & 0x7FF)
        j = np.uint64(_MANTISSAS + 3 * ((b >> (52 - MANTISSA_BITS)) & (_INTERVALS - 1)))
        # m - m0 is exact (same binade), so t carries only the rounding of 1/m0
        t = (mantissa[c] - table[j + 2]) * table[j + 1]
        s = t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * (c5 + t * c6)))))
        m0p = table[j]
        out[c] = table[e] * (m0p + m0p * s)
