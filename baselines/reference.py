"""The reference on the free crank: the yardstick of ``SliderCrank-v0``'s return gap.

``SliderCrank-v0`` has no convex optimum (the crank speed depends on the rod, the rod's
response is nonlinear in the inputs), so its best return is not computable exactly. Its
yardstick is the strongest plan the project computes: the :class:`~baselines.mpc.MPC`
on the episode's TRUE plant (an oracle: it reads the drawn or perturbed parameters of
each episode through ``bind_episode``), with a horizon of two crank periods and more
SQP iterations at the start of the episode. It is a reference, not an optimum: a
policy may beat it, and its gap is then negative.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from slidercrank_env.envs.config import V0, task_id
from slidercrank_env.errors import unexpected_keywords_message

from .base import describe_env
from .mpc import MPC, OPTIONS, _horizon, require_osqp

#: Crank periods of the reference's horizon and SQP iterations at an episode's start.
HORIZON_PERIODS = 2
START_ITERATIONS = 20


class Reference:
    """Oracle MPC on the true plant of each episode, with SB3's ``predict``.

    At each reset the protocol calls ``bind_episode(env)``; the reference reads the
    episode's parameters (``env.unwrapped.episode_params``: the nominal ones, a perturbed
    plant of the robustness grid, or a draw of ``randomize``) and plans on them: an
    :class:`~baselines.mpc.MPC` with ``nominal_params`` set to that plant, ``horizon``
    :data:`HORIZON_PERIODS` crank periods at the reference speed and ``start_iterations``
    :data:`START_ITERATIONS`, built once per distinct plant. ``options`` are the MPC's,
    overriding these defaults (``nominal_params`` is the oracle's own and not an option).
    """

    name = "reference"
    supports = (False,)

    def __init__(self, env, env_kwargs: Mapping[str, Any] | None = None, **options: Any):
        valid = [k for k in OPTIONS if k != "nominal_params"]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise TypeError(unexpected_keywords_message("Reference", unknown, valid))
        require_osqp()
        self.env_info = info = describe_env(env, env_kwargs)
        if info.prescribed:
            raise ValueError(f"env: the reference is the yardstick of {V0}; at prescribed crank speed the exact "
                             f"best return exists: use the 'best-return' oracle")
        self.options = {"horizon": HORIZON_PERIODS * _horizon(None, info), "start_iterations": START_ITERATIONS,
                        **options}
        self._env, self._env_kwargs = env, env_kwargs
        self._plans: dict = {}
        self._mpc: MPC | None = None
        self._armed = False

    @classmethod
    def applies(cls, env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> bool:
        """On the free crank, with OSQP installed."""
        try:
            require_osqp()
        except ImportError:
            return False
        return task_id(env_id) == V0

    def planner(self, plant=None, **options: Any) -> MPC:
        """The MPC that plans on ``plant`` (default the nominal one), with the reference's
        options and ``options`` over them: the oracle's policy where the plant is known
        beforehand, e.g. ``episode_end=False`` for the steady state of an endless run."""
        plant = self.env_info.params if plant is None else plant
        return MPC(self._env, self._env_kwargs, nominal_params=plant, **{**self.options, **options})

    def bind_episode(self, env) -> None:
        """Give the oracle the env of the episode that was just reset (its true plant)."""
        plant = env.unwrapped.episode_params
        if plant not in self._plans:
            self._plans[plant] = MPC(env, nominal_params=plant, **self.options)
        self._mpc = self._plans[plant]
        self._armed = True

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3 protocol, the bound plant's MPC."""
        start = state is None or bool(episode_start is not None and episode_start[0])
        if start:
            if not self._armed:
                raise RuntimeError("reference: an oracle needs the episode's env: call bind_episode(env) after each "
                                   "reset (slidercrank_env.evaluation.rollout does)")
            self._armed = False
        return self._mpc.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)

    def fallback_count(self, state):
        return self._mpc.fallback_count(state)

    def __repr__(self) -> str:
        return f"Reference(env={self.env_info.env_id!r}, horizon={self.options['horizon']})"
