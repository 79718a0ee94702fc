# RL Zoo hyperparameters (python -m rl_zoo3.train --algo ppo --env ID --gym-packages slidercrank_env
#   -conf agents/configs/zoo/ppo.yml): agents/configs/ppo.json's defaults in RL Zoo's format.
# RL Zoo steps n_envs Gymnasium envs in a DummyVecEnv (--vec-env subproc for processes); slidercrank
# train steps the native vector env, with the same hyperparameters.

SliderCrank-v0:
  n_envs: 256
  n_timesteps: 3000000
  normalize: "dict(norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  n_steps: 64
  batch_size: 2048
  n_epochs: 6
  gamma: 0.99
  gae_lambda: 0.98
  learning_rate: !!float 0.0002907674293385971
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  use_sde: True
  sde_sample_freq: 8
  policy_kwargs: "dict(log_std_init=-3.606835276639893, net_arch=dict(pi=[128, 128], vf=[128, 128]), activation_fn=nn.Tanh)"

SliderCrankConstantSpeed-v0:
  n_envs: 8
  n_timesteps: 1000000
  normalize: "dict(norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  n_steps: 512
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 0.0003
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  use_sde: True
  sde_sample_freq: 8
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh)"
