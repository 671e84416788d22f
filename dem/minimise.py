"""Energy minimisation of a frictionless packing by FIRE.

FIRE (Bitzek, Koskinen, Gähler, Moseler & Gumbsch, PRL 97, 170201, 2006) is damped
molecular dynamics that steers the velocity towards the force while the power F.v stays
positive and stops the motion when it turns negative. It reaches mechanical equilibrium of
a jammed packing far sooner than the global viscous damping of the paper's protocol, whose
slow modes near jamming relax at a rate (omega^2 / gamma) that vanishes as omega -> 0: at
phi = 0.65, 50 000 damped steps leave an unbalanced force ratio of 1e-2, and the packing
creeps on when the damping is switched off.

A frictional law has no energy to minimise (its tangential springs depend on the path),
so only frictionless engines are accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import measure
from ._kernels.minimise import steer
from .engine import Engine

# Bitzek et al.'s parameters
_N_MIN = 5
_F_INC = 1.1
_F_DEC = 0.5
_ALPHA_START = 0.1
_F_ALPHA = 0.99
# the smallest step, in units of the engine's (Guenole et al., Comput. Mater. Sci. 175,
# 109584, 2020; LAMMPS min_modify tmin): without it a gas, whose power F.v is never
# positive, halves the step at every step down to 0 within ~1100 steps, and an unjamming
# packing's relaxation stops moving for good
_DT_MIN_FACTOR = 0.02


@dataclass(frozen=True)
class Minimised:
    """Outcome of :func:`fire`: steps taken, the unbalanced force ratio reached, and
    whether it is below the tolerance."""

    steps: int
    unbalanced_force_ratio: float
    converged: bool


class Fire:
    """FIRE's adaptive state (time step, mixing, count of downhill steps) over an engine.

    Used by :func:`fire` and by the protocol's ``method = "fire"`` relaxation, which advances
    it in chunks between its samples. Between chunks the engine keeps the current FIRE step;
    :meth:`restart` returns to the engine's own step and the initial mixing (the protocol
    restarts at every checkpoint, so that a resumed run continues exactly as the
    uninterrupted one).

    Parameters
    ----------
    engine : Engine
        A frictionless engine; its time step is the initial FIRE step.
    max_time_step_factor : float
        Largest FIRE step, in units of the engine's time step (see :func:`fire`).
    """

    def __init__(self, engine: Engine, max_time_step_factor: float = 5.0):
        if engine.frictional:
            raise ValueError(
                f"FIRE: the law {engine.law.name!r} is frictional; its tangential springs "
                "depend on the path, so there is no energy to minimise"
            )
        if not max_time_step_factor >= 1.0:
            raise ValueError("FIRE: max_time_step_factor must be >= 1")
        self.engine = engine
        self.base_time_step = engine.time_step
        self.min_time_step = _DT_MIN_FACTOR * engine.time_step
        self.max_time_step = max_time_step_factor * engine.time_step
        self.restart()

    def restart(self):
        """Back to the engine's own time step and the initial mixing, velocities kept."""
        self.engine.time_step = self.base_time_step
        self.alpha, self.downhill_steps = _ALPHA_START, 0

    def advance(self, n_steps: int):
        """``n_steps`` FIRE steps at fixed box, without the engine's damping."""
        engine, s = self.engine, self.engine.state
        damping, engine.damping_rate = engine.damping_rate, 0.0
        try:
            for _ in range(n_steps):
                engine.advance(1)
                if steer(s.velocity, s.force, self.alpha) > 0.0:
                    self.downhill_steps += 1
                    if self.downhill_steps > _N_MIN:
                        engine.time_step = min(engine.time_step * _F_INC, self.max_time_step)
                        self.alpha *= _F_ALPHA
                else:  # going uphill: steer stopped every particle
                    engine.time_step = max(engine.time_step * _F_DEC, self.min_time_step)
                    self.alpha, self.downhill_steps = _ALPHA_START, 0
        finally:
            engine.damping_rate = damping


def fire(
    engine: Engine,
    tolerance: float = 1e-6,
    max_steps: int = 200_000,
    max_time_step_factor: float = 5.0,
    check_every: int = 500,
) -> Minimised:
    """Minimise the elastic energy of ``engine``'s state at fixed box; velocities end at zero.

    Parameters
    ----------
    engine : Engine
        A frictionless engine; its state is moved in place. Its time step is the initial
        FIRE step and is restored on return; its damping is not used.
    tolerance : float
        Stop once the unbalanced force ratio (:func:`dem.measure.unbalanced_force_ratio`:
        mean |net force| on particles with contacts over the mean contact force) is below.
    max_steps : int
        Give up after this many steps (``converged`` is then False).
    max_time_step_factor : float
        Largest FIRE step, in units of the engine's time step. Measured on 10^4 spheres
        with the linear law at phi = 0.65 from the engine's 0.1 contact times: 2 takes
        74 000 steps to 2.6e-7, 5 takes 23 500, and 10 is unstable and never converges.
    check_every : int
        Steps between two evaluations of the ratio (each builds the contact network).
    """
    if not (0.0 < tolerance and max_steps >= 1):
        raise ValueError("fire: tolerance must be > 0 and max_steps >= 1")
    stepper = Fire(engine, max_time_step_factor)
    ratio, done = _ratio(engine), 0
    try:
        while ratio >= tolerance and done < max_steps:
            chunk = min(check_every, max_steps - done)
            stepper.advance(chunk)
            done += chunk
            ratio = _ratio(engine)
    finally:
        stepper.restart()
        engine.state.velocity[:] = 0.0
    return Minimised(done, ratio, ratio < tolerance)


def _ratio(engine):
    s = engine.state
    network = measure.contact_network(s.position, s.radius, s.box_length, engine.law)
    if network.n_contacts == 0:
        return 0.0  # nothing pushes on anything: a gas is in equilibrium
    return measure.unbalanced_force_ratio(s.force, network)
