# %% [markdown]
# # `HLGaussPPO`: PPO with a categorical critic
#
# The paper (§4.2.2) trains an IMPALA critic with HL-Gauss instead of MSE. `HLGaussPPO` does
# the same for SB3's PPO: the value head outputs 51 logits, the value loss is the HL-Gauss
# cross-entropy against the returns, and the expected value feeds GAE as usual. Here it is
# compared with plain PPO on CartPole-v1 (same seed, same hyper-parameters).
# `HLGAUSS_QUICK=1` shrinks the budget to a smoke test.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from hlgauss_torch import return_range
from hlgauss_torch.sb3 import HLGaussPPO

QUICK = os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")
STEPS = 2_048 if QUICK else 100_000
SEEDS = [0] if QUICK else [0, 1, 2]

# rl-zoo3's PPO settings for CartPole-v1 (8 envs, 32 steps each per rollout)
ppo_kwargs = dict(
    n_steps=32,
    batch_size=256,
    gae_lambda=0.8,
    gamma=0.98,
    n_epochs=20,
    ent_coef=0.0,
    learning_rate=1e-3,
    clip_range=0.2,
)
v_min, v_max = return_range(0.0, 1.0, 0.98)  # (0, 50)
print("support:", v_min, v_max)

# %%
curves = {}
finals = {}
for name, cls, extra in (
    ("PPO (MSE critic)", PPO, {}),
    ("HLGaussPPO", HLGaussPPO, dict(v_min=v_min, v_max=v_max, num_bins=51)),
):
    for seed in SEEDS:
        env = make_vec_env("CartPole-v1", n_envs=8, seed=seed, wrapper_class=Monitor)
        model = cls("MlpPolicy", env, seed=seed, **ppo_kwargs, **extra)
        model.learn(STEPS)
        returns = np.concatenate([e.get_episode_rewards() for e in env.envs])
        curves.setdefault(name, []).append(returns)
        finals.setdefault(name, []).append(evaluate_policy(model, env, n_eval_episodes=10)[0])
    print(f"{name:18s} greedy return {np.mean(finals[name]):6.1f} over {len(SEEDS)} seed(s)")

# %%
for name, runs in curves.items():
    for i, ret in enumerate(runs):
        k = max(1, min(20, len(ret) // 5))
        plt.plot(
            np.convolve(ret, np.ones(k) / k, mode="valid"),
            color="tab:blue" if "HL" in name else "tab:orange",
            label=name if i == 0 else None,
            alpha=0.8,
        )
plt.xlabel("episode (all 8 envs)")
plt.ylabel("return (moving average)")
plt.legend()
plt.show()

# %% [markdown]
# The critic's predicted value distribution for a few states: the cross-entropy gives PPO a
# distribution over returns for free.

# %%
obs = torch.as_tensor(env.reset(), dtype=torch.float32)
with torch.no_grad():
    logits = model.policy.forward_value_logits(obs)
probs = torch.softmax(logits, -1)[:3]
centers = model.policy.value_net.centers
for i, p in enumerate(probs):
    plt.plot(centers.numpy(), p.numpy(), label=f"state {i}")
plt.xlabel("return")
plt.ylabel("probability")
plt.legend()
plt.show()
