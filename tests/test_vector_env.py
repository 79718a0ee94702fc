"""The native vector envs: same code as the single env (bitwise equal at num_envs=1,
autoreset included), Gymnasium's vector conventions, and the SB3 adapter."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import slidercrank_env  # noqa: F401
from slidercrank_env.envs import SliderCrankConstantSpeedVectorEnv, SliderCrankVectorEnv, scale_action
from slidercrank_env.physics import rk4_step

IDS = ["SliderCrank-v0", "SliderCrankConstantSpeed-v0"]
# speed ranges reaching the 2ω resonance at 0.5 ω1, so that some episodes fail
VARIANTS = [{"omega_ref_range": [0.4, 0.5]},
            {"obs_noise": 0.02, "action_delay": 2, "omega_ref_range": [0.35, 0.5]},
            {"randomize": {"EI": [0.9, 1.1], "m_s": [0.8, 1.2]}, "params": {"n_modes": 2}, "observation": "sensors",
             "omega_ref_range": [0.4, 0.5]}]


def make_vec(env_id, num_envs, **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


def policy(env_id, rng, info):
    """Random voltage (partly out of range); on v0 a biased speed controller."""
    a = rng.uniform(-1.3, 1.3, 2 if env_id == "SliderCrank-v0" else 1)
    if env_id == "SliderCrank-v0":
        a[0] = 6 * (info["omega_ref"] - info["theta_dot"]) / info["omega_ref"] + (1.5 if rng.random() < 0.35 else 0.0)
    return a.astype(np.float32)


@pytest.mark.parametrize("env_id", IDS)
def test_make_vec_builds_the_native_env(env_id):
    envs = make_vec(env_id, 3)
    assert isinstance(envs, SliderCrankVectorEnv if env_id == "SliderCrank-v0" else SliderCrankConstantSpeedVectorEnv)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert envs.max_episode_steps == 500 and envs.num_envs == 3
    obs, info = envs.reset(seed=0)
    assert envs.observation_space.contains(obs)
    assert info["q"].shape == (3, 1) and info["_q"].all()
    assert envs.omega_ref_rad_s.shape == (3,)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("kwargs", VARIANTS)
def test_single_equals_vector_bitwise_through_autoresets(env_id, kwargs):
    single = gym.make(env_id, max_episode_steps=60, **kwargs)
    vector = make_vec(env_id, 1, max_episode_steps=60, **kwargs)
    obs_s, info_s = single.reset(seed=3)
    obs_v, info_v = vector.reset(seed=3)
    np.testing.assert_array_equal(obs_v[0], obs_s)
    rng = np.random.default_rng(1)
    ends = {"terminated": 0, "truncated": 0}
    ended = False
    for _ in range(300):
        a = policy(env_id, rng, info_s)
        if ended:  # next-step autoreset: the vector env resets where the single env is reset
            obs_s, info_s = single.reset()
            obs_v, r_v, term_v, trunc_v, info_v = vector.step(a[None])
            assert (r_v[0], term_v[0], trunc_v[0]) == (0.0, False, False)
            ended = False
        else:
            obs_s, r_s, term_s, trunc_s, info_s = single.step(a)
            obs_v, r_v, term_v, trunc_v, info_v = vector.step(a[None])
            assert (r_v[0], term_v[0], trunc_v[0]) == (r_s, term_s, trunc_s)
            if term_s or trunc_s:
                ends["terminated" if term_s else "truncated"] += 1
                ended = True
        np.testing.assert_array_equal(obs_v[0], obs_s)
        for key in ("theta", "theta_dot", "w_mid", "t", "torque", "voltage", "saturated", "diverged", "failure",
                    "omega_ref"):
            assert info_v[key][0] == info_s[key], key
        np.testing.assert_array_equal(info_v["q"][0], info_s["q"])
        np.testing.assert_array_equal(info_v["q_dot"][0], info_s["q_dot"])
        assert info_v["reward_terms"]["vibration"][0] == info_s["reward_terms"]["vibration"]
    assert ends["terminated"] >= 1 and ends["truncated"] >= 1, ends


def test_next_step_autoreset_in_a_batch():
    envs = make_vec("SliderCrankConstantSpeed-v0", 3, max_episode_steps=3)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    envs.reset(seed=0)
    zero = np.zeros((3, 1), dtype=np.float32)
    for _k in range(3):
        obs, reward, terminated, truncated, info = envs.step(zero)
    assert truncated.all() and info["t"] == pytest.approx([0.03] * 3)
    last = obs.copy()
    obs, reward, terminated, truncated, info = envs.step(zero)
    assert (reward == 0).all() and not (terminated | truncated).any() and (info["t"] == 0).all()
    assert not np.array_equal(obs, last)
    obs, *_ = envs.reset(options={"reset_mask": np.array([False, True, False])})
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": [1, 0, 0]})
    with pytest.raises(ValueError, match="options"):
        envs.reset(options={"x_init": 1.0})


@pytest.mark.parametrize("env_id", IDS)
def test_batch_rows_follow_the_physics_api(env_id):
    """Every row of a batch steps exactly like the physics' rk4_step of its own state."""
    envs = make_vec(env_id, 5).unwrapped
    envs.reset(seed=2)
    rng = np.random.default_rng(0)
    prescribed = env_id != "SliderCrank-v0"
    for _ in range(3):
        y = envs.states
        a = rng.uniform(-1.5, 1.5, envs.action_space.shape).astype(np.float32)
        _, _, _, _, info = envs.step(a)
        p = envs.params
        torque, voltage = scale_action(a, p.torque_limit, p.voltage_limit)
        y1, torque_out = rk4_step(envs.model, y, torque, voltage, envs.dt, envs.n_substeps, prescribed=prescribed)
        np.testing.assert_array_equal(envs.states, y1)
        np.testing.assert_array_equal(info["voltage"], voltage)
        np.testing.assert_array_equal(info["torque"], torque_out)


def test_rows_are_independent_and_seeded():
    a, b = make_vec("SliderCrank-v0", 4), make_vec("SliderCrank-v0", 4)
    obs_a, _ = a.reset(seed=5)
    obs_b, _ = b.reset(seed=5)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert len({tuple(row) for row in obs_a}) == 4  # each env drew its own start
    actions = np.zeros((4, 2), dtype=np.float32)
    actions[2, 1] = 1.0
    obs_a, *_ = a.step(actions)
    obs_b, *_ = b.step(np.zeros((4, 2), dtype=np.float32))
    changed = [not np.array_equal(obs_a[i], obs_b[i]) for i in range(4)]
    assert changed == [False, False, True, False]


def test_vector_actions_validated():
    envs = make_vec("SliderCrankConstantSpeed-v0", 2)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        envs.step(np.array([[0.0], [np.nan]], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((3, 1), dtype=np.float32))
    obs, *_ = envs.step([[5.0], [-5.0]])
    np.testing.assert_array_equal(obs[:, -1], [1.0, -1.0])


def test_record_episode_statistics_wrapper_understands_same_step():
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    envs = RecordEpisodeStatistics(make_vec("SliderCrankConstantSpeed-v0", 2, max_episode_steps=5))
    envs.reset(seed=0)
    for _ in range(5):
        _, _, _, truncated, info = envs.step(np.zeros((2, 1), dtype=np.float32))
    assert truncated.all() and info["episode"]["l"].tolist() == [5, 5]


# ----- stable-baselines3 -----------------------------------------------------------------
def test_sb3_adapter_has_vecenv_semantics():
    from agents.sb3_vec_env import SliderCrankSB3VecEnv

    venv = SliderCrankSB3VecEnv("SliderCrankConstantSpeed-v0", num_envs=3, max_episode_steps=4,
                                omega_ref_range=[0.3, 0.4])
    native = make_vec("SliderCrankConstantSpeed-v0", 3, max_episode_steps=4, omega_ref_range=[0.3, 0.4])
    venv.seed(9)
    obs = venv.reset()
    obs_n, _ = native.reset(seed=9)
    np.testing.assert_array_equal(obs, obs_n)
    assert venv.get_attr("omega_ref_rad_s") == list(native.unwrapped.omega_ref_rad_s)
    for k in range(4):
        action = np.full((3, 1), 0.2, dtype=np.float32)
        obs, rewards, dones, infos = venv.step(action)
        obs_n, r_n, term_n, trunc_n, info_n = native.step(action)
        np.testing.assert_array_equal(rewards, r_n.astype(np.float32))
        assert rewards.dtype == np.float32 and dones.tolist() == (term_n | trunc_n).tolist()
        if k < 3:
            np.testing.assert_array_equal(obs, obs_n)
    assert dones.all()  # SB3: done envs come back already reset
    for i in range(3):
        np.testing.assert_array_equal(infos[i]["terminal_observation"], obs_n[i])
        assert infos[i]["TimeLimit.truncated"] is True and infos[i]["t"] == pytest.approx(0.04)
        assert venv.reset_infos[i]["t"] == 0.0
    obs_n, *_ = native.step(action)  # the native env resets in the next step: the same start
    np.testing.assert_array_equal(obs, obs_n)
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 3
    with pytest.raises(AttributeError):
        venv.set_attr("dt", 0.1)


def test_sb3_adapter_infos_are_each_envs_entries_of_the_stacked_info():
    from agents.sb3_vec_env import SliderCrankSB3VecEnv
    from slidercrank_env.envs.info import INFO_KEYS

    venv = SliderCrankSB3VecEnv("SliderCrank-v0", num_envs=3)
    venv.seed(2)
    venv.reset()
    native = SliderCrankVectorEnv(num_envs=3)
    native.reset(seed=2)
    action = np.array([[0.3, -0.2], [1.5, 0.4], [-0.7, 0.0]], dtype=np.float32)
    infos = venv.step(action)[3]
    stacked = native.step(action)[4]
    for i, info in enumerate(infos):
        assert "episode" not in info and info.get("terminal_observation") is None
        assert set(info) == set(INFO_KEYS) | {"TimeLimit.truncated"} and info["TimeLimit.truncated"] is False
        assert type(info["theta"]) is float and info["theta"] == stacked["theta"][i]
        assert np.array_equal(info["q"], stacked["q"][i]) and np.array_equal(info["q_dot"], stacked["q_dot"][i])
        assert info["saturated"] is bool(stacked["saturated"][i]) and info["torque"] == stacked["torque"][i]
        assert info["reward_terms"] == {k: v[i] for k, v in stacked["reward_terms"].items() if not k.startswith("_")}
    assert infos[1]["saturated"] is True and infos[0]["saturated"] is False


def test_sb3_trains_on_the_adapter():
    from stable_baselines3 import PPO

    from agents.sb3_vec_env import SliderCrankSB3VecEnv

    venv = SliderCrankSB3VecEnv("SliderCrank-v0", num_envs=4)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 2)


def test_sb3_subproc_vec_env_with_module_prefixed_id():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    def make():
        return gym.make("slidercrank_env:SliderCrank-v0")

    venv = SubprocVecEnv([make, make])
    try:
        venv.seed(0)
        obs = venv.reset()
        assert obs.shape == (2, 8)
        for _ in range(3):
            obs, rewards, dones, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
        assert np.all(np.isfinite(obs)) and infos[0]["t"] == pytest.approx(0.03)
    finally:
        venv.close()


def test_bench_machinery_smoke(tmp_path):
    """The benchmark's plumbing (no timing assertions: speed is measured by ``slidercrank bench``)."""
    from slidercrank_env import bench

    seconds = bench.measure(repeats=1, single_steps=20, sizes=(4,), vector_env_steps=40, solve_ivp_steps=2,
                            progress=False)
    rows = bench.table(seconds, (4,))
    assert [r["reference"] for r in rows] == ["Pendulum-v1", "Pendulum-v1", "CartPoleVectorEnv N=4", "solve_ivp"]
    assert all(r["us_per_step"] > 0 and r["ratio"] > 0 for r in rows)
    assert "ratio" in bench.format_table(rows)
    bench.plot(rows, str(tmp_path / "ratios.png"))
    assert (tmp_path / "ratios.png").stat().st_size > 1000
    warm = bench.first_start(cold=False)
    assert 0 < warm["import_s"] < warm["single_s"] and warm["vector_after_s"] > 0
    page = bench.markdown(rows, {"warm": warm}, "slidercrank bench --markdown docs/performance.md")
    assert page.startswith("# Performance") and page.count("\n| ") == (1 + len(rows)) + (1 + 1)  # headers + rows
    assert f"| warm | {warm['import_s']:.2f} |" in page and "`slidercrank bench --markdown" in page


@pytest.mark.parametrize("kwargs", VARIANTS[1:])
def test_vector_pickle_round_trip_continues_identically_through_autoresets(kwargs):
    """All arrays of the core are views of one arena: a clone must rebind them to its own
    copy (a clone that shared or split them would drift), pending resets included."""
    import pickle

    envs = make_vec("SliderCrank-v0", 6, max_episode_steps=30, **kwargs)
    envs.reset(seed=3)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.5, 1.5, (90, 6, 2)).astype(np.float32)
    for a in actions[:25]:
        envs.step(a)
    clone = pickle.loads(pickle.dumps(envs))
    resets = 0
    for a in actions[25:]:
        r1, r2 = envs.step(a), clone.step(a)
        resets += int(r1[2].sum() + r1[3].sum())
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(r1[4]["q"], r2[4]["q"])
    assert resets > 0  # the continued stretch went through autoresets
    assert clone.unwrapped._core.table.base is not envs.unwrapped._core.table.base


_PLAIN_ENV_SCRIPT = r"""
import json
import numba
import numpy as np
import gymnasium as gym
import slidercrank_env
assert numba.config.DISABLE_JIT
out = {}
env = gym.make("SliderCrank-v0", obs_noise=0.01, action_delay=1, start="rest")
obs, _ = env.reset(seed=5)
rows = [obs.tolist()]
for a in ([0.3, -0.2], [1.4, 0.6], [-0.5, 0.1]):
    obs, reward, *_ = env.step(np.array(a, dtype=np.float32))
    rows.append(obs.tolist() + [reward])
out["single"] = rows
venv = gym.make_vec("SliderCrank-v0", num_envs=3, vectorization_mode="vector_entry_point", max_episode_steps=2,
                     start="rest")
obs, _ = venv.reset(seed=6)
rows = [obs.tolist()]
for _ in range(3):  # through an autoreset
    obs, reward, *_ = venv.step(np.full((3, 2), 0.25, dtype=np.float32))
    rows.append(obs.tolist() + [reward.tolist()])
out["vector"] = rows
print(json.dumps(out))
"""


def test_envs_run_as_plain_python_like_compiled():
    """With NUMBA_DISABLE_JIT=1 every kernel, including the intrinsics' Python stand-ins
    (``carve``: arena views; ``stack_empty``: the stage arrays), runs as plain numpy: the
    single and the vector env give the compiled trajectories (to an ulp or so of libm)."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    run = subprocess.run([sys.executable, "-c", _PLAIN_ENV_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr
    plain = json.loads(run.stdout)
    single = gym.make("SliderCrank-v0", obs_noise=0.01, action_delay=1, start="rest")
    obs, _ = single.reset(seed=5)
    np.testing.assert_allclose(obs, plain["single"][0], rtol=1e-6, atol=1e-7)
    for a, row in zip(([0.3, -0.2], [1.4, 0.6], [-0.5, 0.1]), plain["single"][1:]):
        obs, reward, *_ = single.step(np.array(a, dtype=np.float32))
        np.testing.assert_allclose(list(obs) + [reward], row, rtol=1e-6, atol=1e-7)
    venv = gym.make_vec("SliderCrank-v0", num_envs=3, vectorization_mode="vector_entry_point", max_episode_steps=2,
                     start="rest")
    obs, _ = venv.reset(seed=6)
    np.testing.assert_allclose(obs, plain["vector"][0], rtol=1e-6, atol=1e-7)
    for row in plain["vector"][1:]:
        obs, reward, *_ = venv.step(np.full((3, 2), 0.25, dtype=np.float32))
        np.testing.assert_allclose(obs, row[:3], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(reward, row[3], rtol=1e-9, atol=1e-12)
