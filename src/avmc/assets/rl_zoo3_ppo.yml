# The paper's PPO settings (Table 1, as avmc's TrainConfig defaults) in rl-zoo3's format:
#   python -m rl_zoo3.train --algo ppo --env avmc/PandaReach-v1 --gym-packages avmc \
#          --conf-file "$(python -c 'import avmc.assets as a, os; print(os.path.join(os.path.dirname(a.__file__), "rl_zoo3_ppo.yml"))')"
# What the zoo cannot carry: avmc's start at the best constant gains (TrainConfig.initial_action,
# the action net's bias) and its fused learner; `avmc train` has both. 2048 steps a rollout over
# 8 envs, observations and rewards normalised (VecNormalize), 2 x 128 Tanh, log std -2.5.
avmc/PandaReach-v1:
  n_envs: 8
  n_timesteps: !!float 300000
  policy: 'MlpPolicy'
  normalize: true
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=dict(pi=[128, 128], vf=[128, 128]), activation_fn=nn.Tanh, log_std_init=-2.5)"
