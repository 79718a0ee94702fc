"""Outside RL libraries on the registered ids, each used as its own documentation shows for a
Gymnasium env (docs/clients.md). The libraries come with the ``clients`` extra; every test is
marked ``clients`` (``-m "not clients"`` deselects them)."""

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401  (registers the ids)

pytestmark = pytest.mark.clients
EXTRA = "the clients extra: pip install -e '.[clients]'"
V0_ID = "slidercrank_env:SliderCrank-v0"
IDS = [V0_ID, "slidercrank_env:SliderCrankConstantSpeed-v0"]


def spaces_of(env_id):
    env = gym.make(env_id)
    return env.observation_space, env.action_space


def reference_steps(env_id, seeds, actions, first_reset=None):
    """Observations and rewards of plain ``gym.make`` envs (one per seed) under ``actions``
    (steps, envs, n_actions); ``first_reset`` = "seed-then-reset" seeds with one reset and
    starts from the next, as Tianshou's ``seed()``."""
    obs, rewards = [], []
    for k, seed in enumerate(seeds):
        env = gym.make(env_id)
        o, _ = env.reset(seed=seed)
        if first_reset == "seed-then-reset":
            o, _ = env.reset()
        trajectory, r = [o], []
        for a in actions[:, k]:
            o, reward, terminated, truncated, _ = env.step(a)
            trajectory.append(o)
            r.append(reward)
            assert not (terminated or truncated), "keep the reference trajectory inside one episode"
        obs.append(trajectory)
        rewards.append(r)
    return np.swapaxes(np.array(obs), 0, 1), np.swapaxes(np.array(rewards), 0, 1)


def small_actions(action_space, steps, num_envs, seed=0):
    rng = np.random.default_rng(seed)
    return (0.1 * action_space.high * rng.uniform(-1, 1, (steps, num_envs, *action_space.shape))).astype(np.float32)


def test_an_action_from_another_process_takes_the_compiled_float32_path():
    """Subprocess workers (Tianshou, SB3, Gymnasium's AsyncVectorEnv) receive unpickled
    actions, whose float32 dtype is equal to, but not, numpy's float32 object: such an
    action must still take the precompiled float32 kernel, not compile a new specialization
    (minutes, in every worker)."""
    import pickle

    from slidercrank_env.envs import step as core

    env = gym.make(V0_ID)
    env.reset(seed=0)
    action = pickle.loads(pickle.dumps(np.zeros(env.action_space.shape, dtype=np.float32)))
    assert action.dtype == np.float32 and action.dtype is not np.dtype(np.float32)
    compiled = set(core.step_one.signatures)
    obs, reward, *_ = env.step(action)
    assert set(core.step_one.signatures) == compiled
    reference = gym.make(V0_ID)
    reference.reset(seed=0)
    ref_obs, ref_reward, *_ = reference.step(np.zeros(env.action_space.shape, dtype=np.float32))
    np.testing.assert_array_equal(obs, ref_obs)
    assert reward == ref_reward


# ----- TorchRL ------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_torchrl_gym_env_passes_check_env_specs_and_rolls_out(env_id):
    pytest.importorskip("torchrl", reason=EXTRA)
    import torch
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    obs_space, act_space = spaces_of(env_id)
    env = GymEnv(env_id)  # passes frameskip=...; our TypeError makes TorchRL drop it
    assert env.wrapper_frame_skip == 1
    check_env_specs(env, seed=0)
    env.set_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)  # random actions may end an episode: TorchRL resets
    assert rollout.batch_size == torch.Size([40])
    assert rollout["observation"].shape == (40, *obs_space.shape)
    assert rollout["observation"].dtype == torch.float32
    assert rollout["action"].shape == (40, *act_space.shape)
    assert (rollout["action"].abs() <= torch.as_tensor(act_space.high)).all()
    assert rollout["next", "reward"].shape == (40, 1)
    assert torch.isfinite(rollout["next", "reward"]).all()
    env.close()


def test_torchrl_applies_its_own_frame_skip_after_our_type_error():
    pytest.importorskip("torchrl", reason=EXTRA)
    import torch
    from torchrl.envs import GymEnv

    with pytest.raises(TypeError, match=r"SliderCrank-v0\(\) got an unexpected keyword argument 'frameskip'; valid: "):
        gym.make(V0_ID, frameskip=2)
    env = GymEnv(V0_ID, frame_skip=2, max_episode_steps=6)
    assert env.wrapper_frame_skip == 2
    zero = lambda td: td.set("action", torch.zeros(env.action_spec.shape))
    rollout = env.rollout(10, policy=zero)
    assert rollout.batch_size == torch.Size([3])  # 6 env steps, two per TorchRL step
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()
    env.close()


# ----- skrl ----------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_skrl_wraps_the_single_env(env_id):
    pytest.importorskip("skrl", reason=EXTRA)
    import torch
    from skrl import config
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.envs.wrappers.torch.gymnasium_envs import GymnasiumWrapper

    config.torch.key = 5  # skrl's seed of the first reset
    env = wrap_env(gym.make(env_id), verbose=False)
    assert isinstance(env, GymnasiumWrapper)
    obs_space, act_space = spaces_of(env_id)
    assert env.num_envs == 1 and env.observation_space == obs_space and env.action_space == act_space
    actions = small_actions(act_space, 5, 1)
    ref_obs, ref_rewards = reference_steps(env_id, [5], actions)
    obs, _ = env.reset()
    assert obs.shape == (1, *obs_space.shape) and obs.dtype == torch.float32
    np.testing.assert_array_equal(obs.numpy()[0], ref_obs[0, 0])
    for t, a in enumerate(actions):
        obs, reward, terminated, truncated, _ = env.step(torch.as_tensor(a))
        assert reward.shape == terminated.shape == truncated.shape == (1, 1)
        np.testing.assert_array_equal(obs.numpy()[0], ref_obs[t + 1, 0])
        assert reward.item() == np.float32(ref_rewards[t, 0])
        assert not terminated.item() and not truncated.item()
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_skrl_wraps_the_native_vector_env(env_id):
    pytest.importorskip("skrl", reason=EXTRA)
    import torch
    from skrl import config
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.envs.wrappers.torch.gymnasium_envs import GymnasiumWrapper

    num_envs = 3
    make = lambda: gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    config.torch.key = 9
    env = wrap_env(make(), verbose=False)  # "auto": detected from the class's direct bases
    assert isinstance(env, GymnasiumWrapper)
    obs_space, act_space = spaces_of(env_id)
    assert env.num_envs == num_envs and env.observation_space == obs_space and env.action_space == act_space
    reference = make()
    ref_obs, _ = reference.reset(seed=9)
    obs, _ = env.reset()
    assert obs.shape == (num_envs, *obs_space.shape) and obs.dtype == torch.float32
    np.testing.assert_array_equal(obs.numpy(), ref_obs)
    for a in small_actions(act_space, 5, num_envs):
        obs, reward, terminated, truncated, info = env.step(torch.as_tensor(a))
        ref_obs, ref_reward, *_ = reference.step(a)
        assert reward.shape == terminated.shape == truncated.shape == (num_envs, 1)
        np.testing.assert_array_equal(obs.numpy(), ref_obs)
        np.testing.assert_array_equal(reward.numpy()[:, 0], ref_reward.astype(np.float32))
        assert info["t"].shape == (num_envs,)
    again, _ = env.reset()  # a vector env autoresets: skrl's reset returns the last observation
    assert torch.equal(again, obs)
    env.close()


# ----- Tianshou ------------------------------------------------------------------------
@pytest.mark.parametrize("venv_cls", ["DummyVectorEnv", "SubprocVectorEnv"])
def test_tianshou_vector_envs_of_gym_make(venv_cls):
    tianshou_env = pytest.importorskip("tianshou.env", reason=EXTRA)
    env_id, num_envs, steps = V0_ID, 2, 6
    # fork: importing torchrl (an earlier test) sets the global start method to spawn, whose
    # workers each import everything again (SB3's test covers fresh worker processes)
    options = {"context": "fork"} if venv_cls == "SubprocVectorEnv" else {}
    venv = getattr(tianshou_env, venv_cls)([lambda: gym.make(env_id) for _ in range(num_envs)], **options)
    obs_space, act_space = spaces_of(env_id)
    actions = small_actions(act_space, steps, num_envs)
    ref_obs, ref_rewards = reference_steps(env_id, [3, 4], actions, first_reset="seed-then-reset")
    venv.seed([3, 4])
    obs, info = venv.reset()
    assert obs.shape == (num_envs, *obs_space.shape) and obs.dtype == np.float32 and len(info) == num_envs
    np.testing.assert_array_equal(obs, ref_obs[0])
    for t in range(steps):
        obs, reward, terminated, truncated, info = venv.step(actions[t])
        np.testing.assert_array_equal(obs, ref_obs[t + 1])
        np.testing.assert_array_equal(reward, ref_rewards[t])
        assert terminated.shape == truncated.shape == (num_envs,) and not (terminated.any() or truncated.any())
        assert [i["env_id"] for i in info] == [0, 1] and all(i["t"] > 0 for i in info)
    venv.close()


# ----- RLlib ---------------------------------------------------------------------------
def test_rllib_ppo_on_the_new_api_stack():
    ray = pytest.importorskip("ray", reason=EXTRA)
    pytest.importorskip("ray.rllib", reason=EXTRA)
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, LEARNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

    config = (
        PPOConfig()
        .environment(V0_ID)
        .env_runners(num_env_runners=1, num_envs_per_env_runner=2, rollout_fragment_length=64)
        .training(train_batch_size_per_learner=128, minibatch_size=64, num_epochs=1)
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[16, 16]))
        .debugging(seed=0)
    )
    assert config.enable_rl_module_and_learner and config.enable_env_runner_and_connector_v2  # the new API stack
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        algo = config.build_algo()
        obs_space, act_space = spaces_of(V0_ID)
        module = algo.get_module()
        assert module.observation_space == obs_space and module.action_space == act_space
        sampled = []
        for _ in range(2):
            result = algo.train()
            sampled.append(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])
            assert np.isfinite(result[LEARNER_RESULTS]["default_policy"]["total_loss"])
        assert sampled[0] >= 128 and sampled[1] >= sampled[0] + 128
        algo.stop()
    finally:
        ray.shutdown()


# ----- Stable-Baselines3 ---------------------------------------------------------------
def test_sb3_subprocess_workers():
    pytest.importorskip("stable_baselines3", reason="the rl extra: pip install -e '.[rl]'")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    obs_space, act_space = spaces_of(V0_ID)
    venv = make_vec_env(V0_ID, n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    in_process = make_vec_env(V0_ID, n_envs=2, seed=0, vec_env_cls=DummyVecEnv)
    try:
        obs = venv.reset()
        assert obs.shape == (2, *obs_space.shape) and obs.dtype == np.float32
        np.testing.assert_array_equal(obs, in_process.reset())
        assert not np.array_equal(obs[0], obs[1])  # seeds 0 and 1
        for a in small_actions(act_space, 5, 2):
            obs, rewards, dones, infos = venv.step(a)
            ref_obs, ref_rewards, _, ref_infos = in_process.step(a)
            np.testing.assert_array_equal(obs, ref_obs)
            np.testing.assert_array_equal(rewards.astype(np.float32), ref_rewards)  # DummyVecEnv stores float32
            assert rewards.shape == (2,) and np.isfinite(rewards).all() and not dones.any()
            assert [i["t"] for i in infos] == [i["t"] for i in ref_infos]
        model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [16]})
        model.learn(total_timesteps=64)
        assert model.num_timesteps == 64
        action, _ = model.predict(obs, deterministic=True)
        assert action.shape == (2, *act_space.shape) and act_space.contains(action[0])
    finally:
        venv.close()
        in_process.close()
