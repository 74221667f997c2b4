"""``holo_env.geometry.bicycle_step`` for one state, compiled (numba): shared by the compiled
roll-out cost (``agents.planning.compiled_cost``) and world-model step
(``agents.networks.compiled_world_model``)."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def bicycle_step_one(px, py, psi, cos_psi, sin_psi, v, accel, steer, dt, half_wheelbase):
    """One explicit-Euler bicycle step from ``[px, py, psi, v]`` with ``cos_psi``, ``sin_psi`` of
    ``psi`` given (a roll-out carries them): ``beta = atan(tan(delta) / 2)`` through its tangent and
    ``cos / sin(psi + beta)`` by the sum formulas, 3 transcendental calls instead of 7.

    :return: ``(px, py, psi, v, cos psi, sin psi)`` of the next state.
    """
    tan_beta = 0.5 * math.tan(steer)
    cos_beta = 1.0 / math.sqrt(1.0 + tan_beta * tan_beta)
    sin_beta = tan_beta * cos_beta
    next_px = px + v * (cos_psi * cos_beta - sin_psi * sin_beta) * dt
    next_py = py + v * (sin_psi * cos_beta + cos_psi * sin_beta) * dt
    next_psi = psi + v * sin_beta / half_wheelbase * dt
    return next_px, next_py, next_psi, v + accel * dt, math.cos(next_psi), math.sin(next_psi)
