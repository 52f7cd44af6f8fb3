# %% [markdown]
# # `HLGaussDQN` in Stable-Baselines3: CartPole and MinAtar
#
# `HLGaussDQN` is SB3's `DQN` with a Q-network that outputs 51 logits per action and a
# cross-entropy loss (HL-Gauss by default). Everything else — replay, exploration, target
# network, callbacks, `evaluate_policy`, saving — is SB3's own. This notebook trains it on
# CartPole, saves and reloads it, reads the logged diagnostics, and trains it on a MinAtar
# game with the small-image CNN. `HLGAUSS_QUICK=1` shrinks every budget to a smoke test.

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from hlgauss_torch import return_range
from hlgauss_torch.sb3 import HLGaussDQN, cartpole_dqn_kwargs, minatar_dqn_kwargs

QUICK = os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")
CARTPOLE_STEPS = 2_000 if QUICK else 50_000
MINATAR_STEPS = 2_000 if QUICK else 100_000
workdir = Path(tempfile.mkdtemp())

# %% [markdown]
# ## CartPole-v1
# Rewards are +1 per step and `gamma = 0.99`, so returns lie in `return_range(0, 1, 0.99)`.
# The other hyper-parameters are rl-zoo3's tuned DQN settings.

# %%
kwargs = cartpole_dqn_kwargs()  # the recipe: rl-zoo3's schedule, loss and support
assert (kwargs["v_min"], kwargs["v_max"]) == return_range(0.0, 1.0, 0.99)
if QUICK:
    kwargs["learning_starts"] = 200
print(kwargs)
model = HLGaussDQN("MlpPolicy", "CartPole-v1", seed=0, **kwargs)
# log SB3's keys and ours to a CSV file we can read back
model.set_logger(configure(str(workdir / "cartpole"), ["csv"]))
model.learn(CARTPOLE_STEPS)
print("greedy return:", evaluate_policy(model, model.get_env(), n_eval_episodes=5))

# %% [markdown]
# ## Save, load, predict
# Every hyper-parameter (loss, support, sigma) is saved with the model.

# %%
model.save(workdir / "dqn_hl")
loaded = HLGaussDQN.load(workdir / "dqn_hl")
obs = model.get_env().reset()
print(loaded.loss, loaded.v_min, loaded.v_max, loaded.num_bins)
print(
    "same actions:",
    (loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]).all(),
)

# %% [markdown]
# ## Reading the diagnostics
# Besides SB3's `train/loss`, `HLGaussDQN` logs `train/target_out_of_support` (the fraction of
# TD targets outside `[v_min, v_max]`, which are clipped: keep it near 0 or widen the support)
# and `train/q_entropy` (nats; it falls from `log 51 = 3.9` as the network grows confident).

# %%
log = pd.read_csv(workdir / "cartpole" / "progress.csv")
cols = [c for c in ("train/loss", "train/target_out_of_support", "train/q_entropy") if c in log]
print(log[["time/total_timesteps", *cols]].dropna().tail())
fig, axes = plt.subplots(1, len(cols), figsize=(4 * len(cols), 2.8))
for ax, col in zip(axes, cols):
    d = log[["time/total_timesteps", col]].dropna()
    ax.plot(d["time/total_timesteps"], d[col])
    ax.set_title(col)
    ax.set_xlabel("env steps")
fig.tight_layout()
plt.show()

# %% [markdown]
# The Q-network exposes the predicted distribution itself: `forward_logits` gives
# `(batch, actions, 51)` logits, `forward` the expected Q-values SB3 acts on.

# %%
obs_t, _ = model.q_net.obs_to_tensor(obs)
with torch.no_grad():
    probs = torch.softmax(model.q_net.forward_logits(obs_t), -1)[0]
for a in range(probs.shape[0]):
    plt.bar(
        model.q_net.centers.numpy(), probs[a].numpy(), width=1.8, alpha=0.6, label=f"action {a}"
    )
plt.xlabel("return")
plt.ylabel("probability")
plt.legend()
plt.show()

# %% [markdown]
# ## MinAtar Breakout
# MinAtar's observations are `10 x 10 x 4` boolean images, too small for SB3's `NatureCNN`:
# with `"CnnPolicy"`, `HLGaussDQN` picks `MinAtarCNN` for small images, and `"MinAtar/..."`
# ids are registered on the fly. Rewards are 0/1 per step, so `[-10, 10]` (the paper's Atari
# support) is ample. `minatar_dqn_kwargs("hl_gauss")` is HL-Gauss's best MinAtar recipe
# (Adam at 3e-3, 3x MSE's best learning rate): there it is level with MSE, which, the simpler
# of equals, is what `minatar_dqn_kwargs()` recommends (benchmarks/README.md, "Why HL-Gauss
# loses at small scale").

# %%
kwargs = minatar_dqn_kwargs("hl_gauss")  # the recipe: schedule, loss, support [-10, 10]
if QUICK:
    kwargs["learning_starts"] = 500
minatar = HLGaussDQN("CnnPolicy", "MinAtar/Breakout-v1", seed=0, **kwargs)
print(minatar.q_net.features_extractor)
minatar.learn(MINATAR_STEPS)
print("greedy return:", evaluate_policy(minatar, minatar.get_env(), n_eval_episodes=5))
