# HLGaussDQN hyper-parameters for rl-zoo3:
#   python -m hlgauss_torch.zoo train --algo hlgauss_dqn --env CartPole-v1
# Every key is an HLGaussDQN (= SB3 DQN) argument or an rl-zoo3 setting. The support
# (v_min, v_max, num_bins) is given at the top level, not in policy_kwargs, so that the
# policy_kwargs sampled by `-optimize` leave it alone.

# rl-zoo3's tuned DQN settings (its dqn.yml), as hlgauss_torch.sb3.cartpole_dqn_kwargs()
# returns them (tests/repo/test_zoo.py checks that they agree), on the support (0, 100) that
# return_range(0, 1, 0.99) gives for rewards of 1.
CartPole-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_rate: !!float 2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 256
  gradient_steps: 128
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256], optimizer_kwargs=dict(fused=True))"
  loss: hl_gauss
  v_min: 0.0
  v_max: 100.0
  num_bins: 51

# MinAtar (pip install minatar; "MinAtar/..." ids are registered by HLGaussDQN): the values
# of hlgauss_torch.sb3.minatar_dqn_kwargs(), the recommended MinAtar agent (at this scale
# MSE at Adam 1e-3; HL-Gauss at its own best, 3e-3, was level with it, not better: see
# benchmarks/README.md), kept in sync with it by tests/repo/test_zoo.py, with "CnnPolicy"
# (MinAtarCNN) and the paper's [-10, 10] support; 5M steps as in MinAtar's paper.
# HL-Gauss's best recipe is the same with loss hl_gauss and learning_rate 3e-3
# (minatar_dqn_kwargs("hl_gauss")).
minatar: &minatar
  n_timesteps: !!float 5e6
  policy: 'CnnPolicy'
  learning_rate: !!float 1e-3
  batch_size: 32
  buffer_size: 100000
  learning_starts: 5000
  gamma: 0.99
  target_update_interval: 1000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.2
  exploration_final_eps: 0.01
  policy_kwargs: "dict(optimizer_kwargs=dict(fused=True))"
  loss: mse
  v_min: -10.0
  v_max: 10.0
  num_bins: 51

MinAtar/Asterix-v1:
  <<: *minatar

MinAtar/Breakout-v1:
  <<: *minatar

MinAtar/Freeway-v1:
  <<: *minatar

MinAtar/Seaquest-v1:
  <<: *minatar

MinAtar/SpaceInvaders-v1:
  <<: *minatar

# Atari (pip install ale-py; e.g. --env BreakoutNoFrameskip-v4): the paper's Appendix B
# (Farebrother et al. 2024: DQN+Adam with HL-Gauss's differences), in agent
# steps of 4 frames: 200M frames, 20k steps before learning, an update every 4 steps, the
# target network every 8k steps, epsilon to 0.01 over 250k steps, Adam at 2.5e-4 with
# eps 3.125e-4, batch 32, a 1M replay buffer, sticky actions 0.25, at most 27k steps (108k
# frames) an episode, 51 bins on [-10, 10], sigma 0.75 bins; rewards clipped to [-1, 1] by
# SB3's AtariWrapper, as in Dopamine.
atari:
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper
  frame_stack: 4
  env_kwargs:
    repeat_action_probability: 0.25
    max_num_frames_per_episode: 108000
  policy: 'CnnPolicy'
  n_timesteps: !!float 5e7
  buffer_size: 1000000
  learning_rate: !!float 2.5e-4
  batch_size: 32
  learning_starts: 20000
  target_update_interval: 8000
  train_freq: 4
  gradient_steps: 1
  gamma: 0.99
  exploration_fraction: 0.005  # 250k of 50M steps
  exploration_final_eps: 0.01
  optimize_memory_usage: False
  policy_kwargs: "dict(optimizer_kwargs=dict(eps=3.125e-4))"
  loss: hl_gauss
  v_min: -10.0
  v_max: 10.0
  num_bins: 51
  sigma_ratio: 0.75
