"""x**p over a block of positive doubles, written so that LLVM vectorises it.

numba's ``**`` calls libm's scalar ``pow``, which stops the vectorisation of the pair loop;
without Intel's SVML (which pip's llvmlite lacks) there is no vector ``pow``. This computes
exp(p ln x) in plain arithmetic and integer bit operations on array views: ln x by the
atanh series on the mantissa reduced to [sqrt(1/2), sqrt(2)), exp by its Taylor series on
r = y - k ln 2 with |r| <= ln(2)/2, and 2^k built in the exponent bits. No step converts
between int64 and double (AVX2 has no instruction for it). Relative error below 2e-14 for
normal doubles x (>= 2.2e-308; subnormals are not handled, and R xi in m^2 never comes
near them) with |p ln x| < 700, tested against ``numpy.power``.
"""

import numpy as np
from numba import njit

# Fused multiply-adds and reciprocals for all kernels, but no assumption that values are
# finite: mu = inf must stay infinite, and a non-finite state must show as such to the
# blow-up checks.
FAST = {"contract", "arcp", "nsz"}

_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE = 0x3FF0000000000000  # bits of 1.0
_TWO52 = 0x4330000000000000  # bits of 2^52: OR an integer < 2^52 in, subtract 2^52
_SQRT2 = 1.4142135623730951
_LN2_HI = 0.693147180369123816490  # ln 2 in two parts so that k * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.4426950408889634
_ROUND = 6755399441055744.0  # 1.5 * 2^52: k + _ROUND holds the integer k in its low bits
_ROUND_BITS = 0x4338000000000000


@njit(cache=True, error_model="numpy", fastmath=FAST)
def power_block(x, p, out, m, mantissa, exponent):
    """out[:m] = x[:m] ** p for x > 0; ``mantissa``, ``exponent``: int64 scratch of size >= m."""
    bits = x.view(np.int64)
    for c in range(m):
        mantissa[c] = (bits[c] & _MANTISSA) | _ONE
        exponent[c] = ((bits[c] >> 52) & 0x7FF) | _TWO52
    mf = mantissa.view(np.float64)
    ef = exponent.view(np.float64)
    for c in range(m):
        v = mf[c]
        e = ef[c] - 4503599627370496.0 - 1023.0
        big = v > _SQRT2
        v = v * 0.5 if big else v
        e = e + 1.0 if big else e
        s = (v - 1.0) / (v + 1.0)
        s2 = s * s
        atanh = s * (
            1.0
            + s2
            * (
                1.0 / 3
                + s2
                * (
                    1.0 / 5
                    + s2
                    * (
                        1.0 / 7
                        + s2
                        * (
                            1.0 / 9
                            + s2
                            * (
                                1.0 / 11
                                + s2
                                * (
                                    1.0 / 13
                                    + s2 * (1.0 / 15 + s2 * (1.0 / 17 + s2 * (1.0 / 19 + s2 / 21)))
                                )
                            )
                        )
                    )
                )
            )
        )
        # p ln x = (p e) ln 2 + 2 p atanh(s), carried as k ln 2 + r
        pe = p * e
        k = np.floor(pe + 0.5)
        r = (pe - k) * _LN2_HI + (pe - k) * _LN2_LO + 2.0 * p * atanh
        j = np.floor(r * _INV_LN2 + 0.5)
        k += j
        r = (r - j * _LN2_HI) - j * _LN2_LO
        out[c] = 1.0 + r * (
            1.0
            + r
            * (
                1.0 / 2
                + r
                * (
                    1.0 / 6
                    + r
                    * (
                        1.0 / 24
                        + r
                        * (
                            1.0 / 120
                            + r
                            * (
                                1.0 / 720
                                + r
                                * (
                                    1.0 / 5040
                                    + r
                                    * (
                                        1.0 / 40320
                                        + r
                                        * (
                                            1.0 / 362880
                                            + r
                                            * (
                                                1.0 / 3628800
                                                + r
                                                * (
                                                    1.0 / 39916800
                                                    + r * (1.0 / 479001600 + r / 6227020800.0)
                                                )
                                            )
                                        )
                                    )
                                )
                            )
                        )
                    )
                )
            )
        )
        mf[c] = k + _ROUND
    for c in range(m):
        mantissa[c] = (((mantissa[c] - _ROUND_BITS) + 1023) & 0x7FF) << 52  # bits of 2^k
    for c in range(m):
        out[c] *= mf[c]
