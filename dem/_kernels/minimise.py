"""FIRE's velocity steering (see dem/minimise.py), one pass over the particles.

A kernel rather than numpy: ``numpy.vdot`` goes to the threaded BLAS, whose spinning
threads then fight numba's for the two cores and slowed each 1-step advance 10-100 times.
"""

import numpy as np
from numba import njit

from .vector_math import FAST


@njit(cache=True, error_model="numpy", fastmath=FAST)
def steer(velocity, force, alpha):
    """v <- (1 - alpha) v + alpha |v| F / |F| if the power F.v > 0, else v <- 0; returns F.v."""
    power = 0.0
    vv = 0.0
    ff = 0.0
    for i in range(velocity.shape[0]):
        for a in range(3):
            power += force[i, a] * velocity[i, a]
            vv += velocity[i, a] * velocity[i, a]
            ff += force[i, a] * force[i, a]
    keep = 1.0 - alpha if power > 0.0 else 0.0
    turn = alpha * np.sqrt(vv / ff) if power > 0.0 else 0.0
    for i in range(velocity.shape[0]):
        for a in range(3):
            velocity[i, a] = keep * velocity[i, a] + turn * force[i, a]
    return power
