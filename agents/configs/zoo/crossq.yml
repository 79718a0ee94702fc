# RL Zoo hyperparameters (python -m rl_zoo3.train --algo crossq --env ID --gym-packages slidercrank_env
#   -conf agents/configs/zoo/crossq.yml): agents/configs/crossq.json's defaults in RL Zoo's format.
# RL Zoo steps n_envs Gymnasium envs in a DummyVecEnv (--vec-env subproc for processes); slidercrank
# train steps the native vector env, with the same hyperparameters.

SliderCrank-v0:
  n_envs: 1
  n_timesteps: 250000
  normalize: "dict(norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  learning_rate: 0.001
  buffer_size: 300000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.995
  train_freq: 1
  gradient_steps: 1
  policy_delay: 3
  ent_coef: 'auto'
  use_sde: False
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[1024, 1024]), batch_norm_momentum=0.01, renorm_warmup_steps=10000, activation_fn=nn.ReLU)"

SliderCrankConstantSpeed-v0:
  n_envs: 1
  n_timesteps: 100000
  normalize: "dict(norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=0.99)"
  policy: 'MlpPolicy'
  learning_rate: 0.001
  buffer_size: 300000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.995
  train_freq: 1
  gradient_steps: 1
  policy_delay: 3
  ent_coef: 'auto'
  use_sde: False
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[1024, 1024]), batch_norm_momentum=0.01, renorm_warmup_steps=10000, activation_fn=nn.ReLU)"
