# RL Zoo hyperparameters (python -m rl_zoo3.train --algo sac --env ID --gym-packages slidercrank_env
#   -conf agents/configs/zoo/sac.yml): agents/configs/sac.json's defaults in RL Zoo's format.
# RL Zoo steps n_envs Gymnasium envs in a DummyVecEnv (--vec-env subproc for processes); slidercrank
# train steps the native vector env, with the same hyperparameters.

SliderCrank-v0:
  n_envs: 1
  n_timesteps: 40000
  normalize: "dict(norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  learning_rate: !!float 0.00073
  buffer_size: 300000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.995
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  ent_coef: 'auto'
  use_sde: False
  policy_kwargs: "dict(net_arch=[128, 128], activation_fn=nn.ReLU)"

SliderCrankConstantSpeed-v0:
  n_envs: 1
  n_timesteps: 30000
  normalize: "dict(norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  learning_rate: !!float 0.00073
  buffer_size: 300000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.995
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  ent_coef: 'auto'
  use_sde: False
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"
