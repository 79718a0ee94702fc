"""Action scaling: one unit of action is the actuator limit (motor torque, piezo voltage).

Real actuators (the default): actions are clipped to [-1, 1], so the torque and voltage
saturate at their limits. Ideal actuators (``ideal_actuators=True``, the paper's
unlimited actuators): the action box is [-1000, 1000] and nothing inside it is clipped.
The rule is :func:`clip_action`, compiled into the environments' step (``envs/step.py``)
and applied by :func:`scale_action` to numpy arrays; controllers call :func:`scale_action`
/ :func:`unscale_action`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._jit import INLINE

#: Half-width of the action box with ideal (unlimited) actuators, in units of the limits.
IDEAL_BOUND = 1e3


def action_bound(ideal: bool) -> float:
    """Half-width of the action box: 1 (real actuators) or IDEAL_BOUND (ideal)."""
    return IDEAL_BOUND if ideal else 1.0


@njit(**INLINE)
def clip_action(x, bound):
    """An action (a scalar) clipped to [-bound, bound], by selects: min and max compile to
    branches, which would keep the step's loops over the envs from vectorizing."""
    a = x if x < bound else bound
    return a if a > -bound else -bound


def _clip(a: np.ndarray, bound: float) -> np.ndarray:
    """:func:`clip_action` of every element of ``a``."""
    a = np.where(a < bound, a, bound)
    return np.where(a > -bound, a, -bound)


def _finite(name, x) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return arr


def scale_action(action, torque_limit: float, voltage_limit: float, ideal: bool = False):
    """(torque [N m], voltage [V]) from action(s) of shape (..., 2) = (torque, voltage) or
    (..., 1) = (voltage,) for the constant-speed task (torque 0 then). Clipped to the box.

    >>> scale_action([0.5, -2.0], 1.0, 1000.0)
    (array(0.5), array(-1000.))
    >>> scale_action([[0.3]], 1.0, 1000.0)
    (array([0.]), array([300.]))
    """
    a = _finite("action", action)
    if a.ndim == 0 or a.shape[-1] not in (1, 2):
        raise ValueError(f"action must have a last axis of size 2 (torque, voltage) or 1 (voltage), got {a.shape}")
    bound = action_bound(ideal)
    a = _clip(a, bound)
    volt = np.asarray(a[..., -1] * float(voltage_limit))
    torque = np.asarray(a[..., 0] * float(torque_limit)) if a.shape[-1] == 2 else np.zeros_like(volt)
    return torque, volt


def unscale_action(torque, voltage, torque_limit: float, voltage_limit: float) -> np.ndarray:
    """Action(s) in env units from torque [N m] and voltage [V]; ``torque=None`` gives the
    constant-speed task's (..., 1) voltage action. Not clipped.

    >>> unscale_action(0.25, 500.0, 1.0, 1000.0)
    array([0.25, 0.5 ])
    >>> unscale_action(None, [100.0, -200.0], 1.0, 1000.0)
    array([[ 0.1],
           [-0.2]])
    """
    v = _finite("voltage", voltage) / float(voltage_limit)
    if torque is None:
        return v[..., None]
    t = _finite("torque", torque) / float(torque_limit)
    t, v = np.broadcast_arrays(t, v)
    return np.stack([t, v], axis=-1)
