"""The golden trajectories: fixed-seed rollouts of both tasks, single and vector, over the
options that change the step kernel's code paths. ``python tests/golden.py OUT.npz`` writes
them; tests/test_golden.py checks the package reproduces tests/data/golden.npz bit for bit."""

from __future__ import annotations

import sys

import numpy as np

CASES = {
    "v0": ("SliderCrank-v0", {}),
    "cs": ("SliderCrankConstantSpeed-v0", {}),
    "v0_rest_ideal": ("SliderCrank-v0", {"start": "rest", "ideal_actuators": True}),
    "v0_three_axial": ("SliderCrank-v0", {"params": {"n_modes": 3, "axial_load": True}, "omega_ref_range": [0.2, 0.45]}),
    "cs_sensors_noise_delay": ("SliderCrankConstantSpeed-v0", {"observation": "sensors", "obs_noise": 0.05,
                                                              "action_delay": 2}),
    "v0_randomized": ("SliderCrank-v0", {"randomize": {"EI": [0.8, 1.2], "m_s": [0.9, 1.1]}, "obs_noise": 0.01}),
    "cs_gravity_two": ("SliderCrankConstantSpeed-v0", {"params": {"n_modes": 2, "g": 9.81}, "dt": 0.02}),
}
STEPS = 60
NUM_ENVS = 3
KEYS = ("theta", "theta_dot", "q", "q_dot", "w_mid", "t", "torque", "voltage", "omega_ref", "saturated", "diverged",
        "failure")


def _record(out: dict, prefix: str, obs, reward, terminated, truncated, info) -> None:
    out.setdefault(f"{prefix}/obs", []).append(np.array(obs))
    out.setdefault(f"{prefix}/reward", []).append(np.array(reward, dtype=np.float64))
    out.setdefault(f"{prefix}/done", []).append(np.array([terminated, truncated]))
    for k in KEYS:
        out.setdefault(f"{prefix}/{k}", []).append(np.array(info[k], dtype=np.float64))
    for k, v in info["reward_terms"].items():
        out.setdefault(f"{prefix}/term_{k}", []).append(np.array(v, dtype=np.float64))


def rollouts() -> dict[str, np.ndarray]:
    import gymnasium as gym

    import slidercrank_env  # noqa: F401

    out: dict[str, list] = {}
    for name, (env_id, kwargs) in CASES.items():
        env = gym.make(env_id, max_episode_steps=40, **kwargs)
        rng = np.random.default_rng(7)
        obs, info = env.reset(seed=3)
        _record(out, f"{name}/single", obs, 0.0, False, False, info)
        for _ in range(STEPS):
            a = rng.uniform(-1.3, 1.3, env.action_space.shape).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(a)
            _record(out, f"{name}/single", obs, reward, terminated, truncated, info)
            if terminated or truncated:
                obs, info = env.reset()
        envs = gym.make_vec(env_id, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point",
                            max_episode_steps=25, **kwargs)
        obs, info = envs.reset(seed=5)
        _record(out, f"{name}/vector", obs, np.zeros(NUM_ENVS), np.zeros(NUM_ENVS, bool), np.zeros(NUM_ENVS, bool),
                info)
        for _ in range(STEPS):
            a = rng.uniform(-1.3, 1.3, envs.action_space.shape).astype(np.float32)
            _record(out, f"{name}/vector", *envs.step(a))
    return {k: np.array(v) for k, v in out.items()}


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **rollouts())
