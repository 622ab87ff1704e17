"""Angles and frames: the one home of angle wrapping and SUMO's angle convention (numpy only).

Two wrapping conventions are in use, each bit for bit as the stage that first wrote it computes it (the
two differ in the last bit of a float64, so switching a stage from one to the other would change its
output files): :func:`wrap_angle` into (-pi, pi] (yaws of recorded vehicles and scenes) and
:func:`wrap_angle_left` into [-pi, pi) (headings relative to the ego in counterfactual tracks).
:func:`angle_between` is the unsigned difference in [0, pi] (every angular delta).
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2 * math.pi


def wrap_angle(a: float | np.ndarray) -> np.ndarray:
    """Angle(s) [rad] wrapped into (-pi, pi] (in the input's float dtype)."""
    return -(((-np.asarray(a)) + math.pi) % _TWO_PI - math.pi)


def wrap_angle_left(a: float | np.ndarray) -> np.ndarray:
    """Angle(s) [rad] wrapped into [-pi, pi)."""
    return (np.asarray(a) + math.pi) % _TWO_PI - math.pi


def angle_between(a: float | np.ndarray) -> np.ndarray:
    """The unsigned size of an angle difference ``a`` [rad], in [0, pi]."""
    return np.abs(wrap_angle_left(a))


def sumo_angle_to_yaw(angle_deg: float | np.ndarray) -> float | np.ndarray:
    """SUMO angle [deg, clockwise from north] -> yaw [rad, counter-clockwise from +x], in (-pi, pi]."""
    wrapped = wrap_angle(np.radians(90.0 - np.asarray(angle_deg, dtype=np.float64)))
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped
