"""Exact linear structure of the tasks, read off the project's compiled step (no second model).

Constant-speed task. With the crank speed prescribed, one control step of the compiled
integrator (``slidercrank_env.physics.advance`` with ``prescribed=True``, the env's ``dt``
and RK4 sub-steps) maps the modal state ``x = (q_1..q_n, q_dot_1..q_dot_n)`` [m, m/s] and
the held voltage ``V`` [V] affinely,

    x_{k+1} = A_k x_k + B_k V_k + c_k,

with ``A_k, B_k, c_k`` functions of the crank angle at the start of step k only (the
modal rows are linear in q, q_dot and V for any number of modes; gravity enters ``c_k``).
:func:`constant_speed_steps` gets them by evaluating the step, in one batched compiled
call, on the zero state and on basis-perturbed states: linearity makes these differences
exact up to round-off (``tests/test_linear_model.py`` checks superposition). The
axial-load option makes the mass matrix depend on q (docs/model.md §7), so the map is not
affine there and these functions raise ``ValueError``.

The mid-span deflection is ``w = output_row(params) @ x`` (the env's ``info["w_mid"]``),
and over a horizon the deflections after each step are affine in the start state and the
voltages: ``w_{1..T} = G x_0 + H V + g`` (:meth:`AffineSteps.condensed`).

Full task (``SliderCrank-v0``). :func:`linearize_full_steps` linearizes the same compiled
step (free crank) around given states and inputs by batched central differences.

Voltages here are in volts. The envs' actions are ``V / voltage_limit`` clipped to the
action box (±1 with the real actuators, ±``IDEAL_BOUND`` ideal, ``envs/actions.py``), so
the voltage bound of a plan is :func:`voltage_bound`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from slidercrank_env.envs.actions import action_bound
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, advance, substeps

#: Crank turn per RK4 sub-step that the envs never exceed (``envs/config.substeps_for``).
MAX_TURN_PER_SUBSTEP = 0.15


def env_substeps(params: SliderCrankParams, omega: float, dt: float) -> int:
    """RK4 sub-steps per control period the envs use for these parameters (no
    randomization) at crank speed ``omega`` [rad/s]: ``substeps_for`` of ``envs/config``.
    An env with ``randomize`` may use more; read ``env.unwrapped.n_substeps`` then."""
    return max(substeps(SliderCrankModel(params), dt), math.ceil(abs(omega) * dt / MAX_TURN_PER_SUBSTEP - 1e-9))


def voltage_bound(params: SliderCrankParams, ideal_actuators: bool = False) -> float:
    """Largest |V| [V] an env applies: the action box times ``voltage_limit``."""
    return action_bound(bool(ideal_actuators)) * params.voltage_limit


def output_row(params: SliderCrankParams) -> np.ndarray:
    """Row C (2n,) with w(l/2) = C @ (q, q_dot), from the model's ``midspan_deflection``."""
    n = params.n_modes
    xi = np.hstack([np.zeros((n, 1)), np.eye(n)])
    return np.concatenate([SliderCrankModel(params).midspan_deflection(xi), np.zeros(n)])


def _check_linear(params: SliderCrankParams) -> None:
    if not isinstance(params, SliderCrankParams):
        raise ValueError(f"params must be SliderCrankParams, got {type(params).__name__}")
    if params.axial_load:
        raise ValueError("params: with axial_load=True the prescribed-speed rod is nonlinear in q (the slider "
                         "terms m_s X_i X_j of the mass matrix grow with q^2, docs/model.md §7): no affine step map")


def state_scales(params: SliderCrankParams) -> np.ndarray:
    """Typical magnitudes of (q, q_dot) (2n,): l/15 per mode and l/15 omega_i; the sizes of
    the basis perturbations (any size is exact for an affine map; these keep round-off
    relative to the deflection scale)."""
    w = params.l / 15
    return np.concatenate([np.full(params.n_modes, w), w * params.omegas])


@dataclass(frozen=True)
class CondensedPrediction:
    """Deflections after each of T steps: ``w = G @ x0 + H @ V + g`` [m].

    ``G`` (T, 2n), ``H`` (T, T) lower triangular (``H[k, j]``: effect of V_j on w_{k+1},
    zero for j > k), ``g`` (T,) the deflections from x0 = 0 at V = 0."""

    G: np.ndarray
    H: np.ndarray
    g: np.ndarray

    def predict(self, x0, voltages) -> np.ndarray:
        return self.G @ np.asarray(x0, dtype=np.float64) + self.H @ np.asarray(voltages, dtype=np.float64) + self.g


@dataclass(frozen=True)
class AffineSteps:
    """``x_{k+1} = A[k] @ x_k + B[k] * V_k + c[k]`` for k = 0..T-1, x = (q, q_dot) [SI], V [V].

    ``theta`` (T + 1,) holds the crank angle at the start of every step (and after the
    last), as the env's integrator advances it; ``omega`` the crank speed [rad/s]; ``dt``
    and ``n_sub`` the control period and RK4 sub-steps the maps were computed with;
    ``C`` the output row (w = C @ x)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    theta: np.ndarray
    omega: float
    dt: float
    n_sub: int
    C: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_state(self) -> int:
        return int(self.A.shape[1])

    def window(self, start: int, stop: int) -> AffineSteps:
        """The maps of steps start..stop-1 (a receding horizon inside a longer plan)."""
        if not 0 <= start <= stop <= self.n_steps:
            raise ValueError(f"window must satisfy 0 <= start <= stop <= {self.n_steps}, got ({start}, {stop})")
        return AffineSteps(self.A[start:stop], self.B[start:stop], self.c[start:stop], self.theta[start:stop + 1],
                           self.omega, self.dt, self.n_sub, self.C)

    def rollout(self, x0, voltages) -> np.ndarray:
        """States x_0..x_T (T + 1, 2n) under the voltages (T,)."""
        v = np.asarray(voltages, dtype=np.float64)
        if v.shape != (self.n_steps,):
            raise ValueError(f"voltages must have shape ({self.n_steps},), got {v.shape}")
        x = np.empty((self.n_steps + 1, self.n_state))
        x[0] = x0
        for k in range(self.n_steps):
            x[k + 1] = self.A[k] @ x[k] + self.B[k] * v[k] + self.c[k]
        return x

    def condensed(self) -> CondensedPrediction:
        """:class:`CondensedPrediction` of w_1..w_T (cached)."""
        return self._maps[0]

    def transition(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map of the whole horizon, ``x_T = Phi @ x_0 + Gamma @ V + d``: Phi (2n, 2n),
        Gamma (2n, T), d (2n,) (cached; over whole crank periods Phi is the monodromy matrix)."""
        return self._maps[1]

    @cached_property
    def _maps(self) -> tuple[CondensedPrediction, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        T, S = self.n_steps, self.n_state
        Phi = np.eye(S)
        Gam = np.zeros((S, T))
        d = np.zeros(S)
        G, H, g = np.empty((T, S)), np.zeros((T, T)), np.empty(T)
        for k in range(T):
            Phi = self.A[k] @ Phi
            Gam[:, :k] = self.A[k] @ Gam[:, :k]
            Gam[:, k] = self.B[k]
            d = self.A[k] @ d + self.c[k]
            G[k], g[k] = self.C @ Phi, self.C @ d
            H[k, :k + 1] = self.C @ Gam[:, :k + 1]
        return CondensedPrediction(G, H, g), (Phi, Gam, d)


def crank_angles(params: SliderCrankParams, theta0: float, omega: float, n_steps: int, dt: float,
                 n_sub: int) -> np.ndarray:
    """theta at the start of steps 0..n_steps, as the compiled prescribed-speed step advances it."""
    model = SliderCrankModel(params)
    N = model.n_dof
    Y = np.zeros((2 * N, 1))
    Y[0, 0], Y[N, 0] = theta0, omega
    zero, out = np.zeros(1), np.empty(1)
    theta = np.empty(n_steps + 1)
    theta[0] = theta0
    for k in range(n_steps):
        advance(model, Y, zero, zero, dt, n_sub, True, out)
        theta[k + 1] = Y[0, 0]
    return theta


def constant_speed_steps(params: SliderCrankParams, theta0: float, omega: float, n_steps: int, dt: float = 0.01,
                         n_sub: int | None = None) -> AffineSteps:
    """The affine step maps of ``n_steps`` control steps from crank angle ``theta0`` [rad] at
    speed ``omega`` [rad/s] (``n_sub`` defaults to :func:`env_substeps`)."""
    _check_linear(params)
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step in s, got {dt!r}")
    n_sub = env_substeps(params, omega, dt) if n_sub is None else int(n_sub)
    if n_sub < 1:
        raise ValueError(f"n_sub must be >= 1, got {n_sub!r}")
    theta = crank_angles(params, float(theta0), float(omega), int(n_steps), float(dt), n_sub)
    model = SliderCrankModel(params)
    n, N, T = params.n_modes, params.n_modes + 1, int(n_steps)
    S = 2 * n
    rows = np.r_[1:N, N + 1:2 * N]
    scale = state_scales(params)
    v_scale = params.voltage_limit
    P = S + 2  # per step: the zero state, S state perturbations, one voltage perturbation
    Y = np.zeros((2 * N, T, P))
    Y[0] = theta[:T, None]
    Y[N] = omega
    Y[rows, :, 1 + np.arange(S)] = scale[:, None]  # separated index arrays: the (S,) axis comes first
    volt = np.zeros((T, P))
    volt[:, -1] = v_scale
    Ys = np.ascontiguousarray(Y.reshape(2 * N, T * P))
    out = np.empty(T * P)
    advance(model, Ys, np.zeros(T * P), np.ascontiguousarray(volt.reshape(-1)), float(dt), n_sub, True, out)
    X = Ys[rows].reshape(S, T, P)
    c = X[:, :, 0].T.copy()
    A = np.transpose((X[:, :, 1:1 + S] - X[:, :, :1]) / scale[None, None, :], (1, 0, 2)).copy()
    B = ((X[:, :, -1] - X[:, :, 0]) / v_scale).T.copy()
    return AffineSteps(A=A, B=B, c=c, theta=theta, omega=float(omega), dt=float(dt), n_sub=n_sub,
                       C=output_row(params))


def episode_steps(env, n_steps: int | None = None) -> tuple[AffineSteps, np.ndarray]:
    """The step maps of the current episode of a constant-speed env (after ``reset``) and
    its true start state x_0: the episode's parameters, crank angle and speed, the env's
    dt and sub-steps. ``n_steps`` defaults to the env's time limit."""
    u = env.unwrapped
    if not u.layout.prescribed:
        raise ValueError("env: the free-crank task SliderCrank-v0 has no affine step map in the voltage "
                         "(the crank speed depends on the rod); use linearize_full_steps")
    if n_steps is None:
        n_steps = _time_limit(env)
    params = u.episode_params
    state = u.state
    N = params.n_modes + 1
    x0 = np.concatenate([state[1:N], state[N + 1:]])
    steps = constant_speed_steps(params, float(state[0]), float(state[N]), n_steps, u.dt, u.n_substeps)
    return steps, x0


def _time_limit(env) -> int:
    spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
    steps = getattr(spec, "max_episode_steps", None)
    if steps is None:
        raise ValueError("env has no time limit (spec.max_episode_steps); give n_steps")
    return int(steps)


# ----- the full task --------------------------------------------------------------------------
def full_scales(params: SliderCrankParams) -> tuple[np.ndarray, np.ndarray]:
    """Typical magnitudes of the full state [theta, q, theta_dot, q_dot] (2N,) and of the
    inputs (torque, voltage): 1 rad, l/15, omega_1, l/15 omega_i; the actuator limits."""
    w = params.l / 15
    n = params.n_modes
    x = np.concatenate([[1.0], np.full(n, w), [params.omega_1], w * params.omegas])
    return x, np.array([params.torque_limit, params.voltage_limit])


#: Central-difference step as a fraction of each variable's scale: eps^(1/3), the step that
#: balances the O(h^2) truncation against the O(eps / h) round-off.
CENTRAL_STEP = float(np.finfo(np.float64).eps ** (1 / 3))


def linearize_full_steps(params: SliderCrankParams, states, torques, voltages, dt: float = 0.01,
                         n_sub: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of one control step of ``SliderCrank-v0``'s compiled integrator (free
    crank) at each of K points: ``y_next ≈ f + A (y - y_bar) + B (u - u_bar)``.

    ``states`` (K, 2N) = [theta, q, theta_dot, q_dot] [SI], ``torques``/``voltages`` (K,)
    [N m, V]. Returns ``f`` (K, 2N) the step of the points themselves, ``A`` (K, 2N, 2N),
    ``B`` (K, 2N, 2) (columns torque, voltage). Central differences of step
    ``CENTRAL_STEP`` times :func:`full_scales`, all points and perturbations in one batched
    compiled call; theta is wrapped into [0, 2 pi) for the differences (the dynamics see
    it only through cos and sin), so a large crank angle costs no precision. Error per
    entry: O(h^2) truncation with h = CENTRAL_STEP scale, plus round-off of order
    eps^(2/3) relative to the entry's scale. ``n_sub`` defaults to :func:`env_substeps`
    at the largest |theta_dot|."""
    if not isinstance(params, SliderCrankParams):
        raise ValueError(f"params must be SliderCrankParams, got {type(params).__name__}")
    model = SliderCrankModel(params)
    N = model.n_dof
    Y0 = np.array(states, dtype=np.float64, ndmin=2)
    if Y0.ndim != 2 or Y0.shape[1] != 2 * N:
        raise ValueError(f"states must have shape (K, {2 * N}), got {np.shape(states)}")
    K = Y0.shape[0]
    U0 = np.stack([np.broadcast_to(np.asarray(torques, dtype=np.float64), (K,)),
                   np.broadcast_to(np.asarray(voltages, dtype=np.float64), (K,))], axis=1)
    if not (np.all(np.isfinite(Y0)) and np.all(np.isfinite(U0))):
        raise ValueError("states, torques and voltages must be finite")
    if n_sub is None:
        n_sub = env_substeps(params, float(np.max(np.abs(Y0[:, N]))), dt)
    x_scale, u_scale = full_scales(params)
    hx, hu = CENTRAL_STEP * x_scale, CENTRAL_STEP * u_scale
    turns = np.floor(Y0[:, 0] / (2 * math.pi)) * 2 * math.pi
    base = Y0.copy()
    base[:, 0] -= turns
    D = 2 * N + 2
    # per point: the point, then +h and -h along every state and input direction
    Y = np.repeat(base[:, None, :], 1 + 2 * D, axis=1)
    U = np.repeat(U0[:, None, :], 1 + 2 * D, axis=1)
    for j in range(2 * N):
        Y[:, 1 + j, j] += hx[j]
        Y[:, 1 + D + j, j] -= hx[j]
    for j in range(2):
        U[:, 1 + 2 * N + j, j] += hu[j]
        U[:, 1 + D + 2 * N + j, j] -= hu[j]
    flat = np.ascontiguousarray(Y.reshape(-1, 2 * N).T)
    tau = np.ascontiguousarray(U[..., 0].reshape(-1))
    volt = np.ascontiguousarray(U[..., 1].reshape(-1))
    out = np.empty(tau.shape[0])
    advance(model, flat, tau, volt, float(dt), int(n_sub), False, out)
    Z = flat.T.reshape(K, 1 + 2 * D, 2 * N)
    steps = np.concatenate([hx, hu])
    J = (Z[:, 1:1 + D] - Z[:, 1 + D:]) / (2 * steps[None, :, None])  # (K, D, 2N): d y_next / d var
    J = np.transpose(J, (0, 2, 1))
    f = Z[:, 0].copy()
    f[:, 0] += turns
    return f, J[:, :, :2 * N].copy(), J[:, :, 2 * N:].copy()
