# %% [markdown]
# # A single-file DQN in plain PyTorch, with `--loss mse|hl_gauss`
#
# A complete DQN on CartPole-v1 in the style of the widely copied single-file agents (Adam,
# batch 128, one update every 10 steps, the target network copied every 500 steps, epsilon
# decayed linearly over half the run), at Adam 1e-3, the best rate of both losses here. With
# `loss="hl_gauss"` three things differ from the MSE agent, and nothing else:
#
# 1. the last layer outputs `num_actions * num_bins` logits instead of `num_actions` values;
# 2. the Q-values are the expected values of those logits
#    (`loss_fn.value_from_logits(logits)`), for acting and for the TD target;
# 3. the TD loss is `loss_fn(logits of the taken actions, td_target)` instead of
#    `F.mse_loss(q of the taken actions, td_target)`.
#
# The support is `[0, 100]`: CartPole pays 1 a step and `gamma = 0.99`, so no return exceeds
# `1 / (1 - gamma) = 100`. Run it as a script (`python examples/05_plain_pytorch_dqn.py --loss
# hl_gauss --learning-rate 1e-3 --seeds 0 1 2`; `--help` lists every flag) or as this
# notebook; `HLGAUSS_QUICK=1` shrinks it to a smoke test.
# `benchmarks/rl_diagnose_cartpole.py` runs this same `train()` over seeds and settings.
#
# **Measured on this agent** (`benchmarks/results/cartpole_settle.md`: 10 seeds, 50k steps,
# each loss over Adam 2.5e-4, 1e-3 and 3e-3): both losses learn best at 1e-3, this file's
# default (the single-file agents' usual 2.5e-4 is too small for the cross-entropy, whose
# gradient is bounded, and for MSE too). There, each at its best, MSE learned faster than
# HL-Gauss, and HL-Gauss often collapsed after reaching the 500-step cap; a wider sigma or a
# padded support made the collapse rarer without a larger area. On this agent switching to
# HL-Gauss does not pay; the README's "Switching" section says where it did.

# %%
import argparse
import os
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hlgauss_torch import HLGaussLoss, padded_range


@dataclass
class Config:
    loss: str = "hl_gauss"  # "mse", "hl_gauss" or "mse_categorical" (MSE on the expected value)
    seed: int = 0
    total_steps: int = 50_000
    learning_rate: float = 1e-3
    adam_eps: float = 1e-8
    batch_size: int = 128
    buffer_size: int = 10_000
    gamma: float = 0.99
    learning_starts: int = 10_000
    train_every: int = 10
    target_every: int = 500
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.5
    v_min: float = 0.0
    v_max: float = 100.0
    num_bins: int = 51
    sigma_ratio: float = 0.75
    padded: bool = False  # widen [v_min, v_max] with padded_range
    init_value: float | None = None  # start the categorical head's prediction here


# %% [markdown]
# The network is the same for both losses but for its last layer's width.
# `init_value` (categorical heads only) sets the last layer's bias to the log of the
# HL-Gauss target of that value, so the head starts predicting it (by default a categorical
# head starts near the middle of the support, 50 here, where an MSE head starts near 0).


# %%
class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, num_actions: int, num_bins: int = 1) -> None:
        super().__init__()
        self.num_actions, self.num_bins = num_actions, num_bins
        self.net = nn.Sequential(
            nn.Linear(obs_dim, 120),
            nn.ReLU(),
            nn.Linear(120, 84),
            nn.ReLU(),
            nn.Linear(84, num_actions * num_bins),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)  # (B, A) for MSE, (B, A, K) logits for a categorical head
        return out if self.num_bins == 1 else out.view(-1, self.num_actions, self.num_bins)


def make_loss(cfg: Config) -> HLGaussLoss | None:
    if cfg.loss == "mse":
        return None
    lo, hi = cfg.v_min, cfg.v_max
    if cfg.padded:
        lo, hi = padded_range(lo, hi, cfg.num_bins, sigma_ratio=cfg.sigma_ratio)
    return HLGaussLoss(lo, hi, cfg.num_bins, sigma_ratio=cfg.sigma_ratio)


def q_values(net: QNetwork, loss_fn: HLGaussLoss | None, obs: torch.Tensor) -> torch.Tensor:
    """(B, A) Q-values: the network's outputs, or the expected values of its logits."""
    out = net(obs)
    return out if loss_fn is None else loss_fn.value_from_logits(out)


# %% [markdown]
# Training. The categorical lines are the `loss_fn` branches: the taken actions' logits are
# `logits[arange(B), actions]` (shape `(B, K)`), and the TD target is built from the target
# network's expected values exactly as the MSE agent builds it from its Q-values.


# %%
def train(cfg: Config, on_update: Callable[..., None] | None = None) -> dict[str, list[float]]:
    """Trains one agent; returns the training episodes' returns and the steps they ended at.

    ``on_update(step, outputs, taken, td_target, dones, rewards, q_net)``, if given, is
    called after each backward pass (before the optimizer step), for diagnostics.
    """
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    env = gym.make("CartPole-v1")
    obs_dim, num_actions = env.observation_space.shape[0], int(env.action_space.n)
    loss_fn = make_loss(cfg)
    k = 1 if loss_fn is None else cfg.num_bins
    q_net, target_net = QNetwork(obs_dim, num_actions, k), QNetwork(obs_dim, num_actions, k)
    if loss_fn is not None and cfg.init_value is not None:
        target = loss_fn.transform_to_probs(torch.tensor(cfg.init_value))
        q_net.net[-1].bias.data.copy_(target.clamp_min(1e-6).log().repeat(num_actions))
    target_net.load_state_dict(q_net.state_dict())
    opt = torch.optim.Adam(q_net.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps)

    buf_obs = np.zeros((cfg.buffer_size, obs_dim), np.float32)
    buf_next = np.zeros_like(buf_obs)
    buf_act = np.zeros(cfg.buffer_size, np.int64)
    buf_rew = np.zeros(cfg.buffer_size, np.float32)
    buf_done = np.zeros(cfg.buffer_size, np.float32)
    returns: list[float] = []
    ends: list[float] = []
    obs, _ = env.reset(seed=cfg.seed)
    env.action_space.seed(cfg.seed)
    episode_return = 0.0
    for step in range(cfg.total_steps):
        frac = min(1.0, step / (cfg.eps_fraction * cfg.total_steps))
        eps = cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)
        if random.random() < eps:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = int(q_values(q_net, loss_fn, torch.as_tensor(obs)[None]).argmax())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        i = step % cfg.buffer_size
        buf_obs[i], buf_next[i], buf_act[i] = obs, next_obs, action
        buf_rew[i], buf_done[i] = reward, float(terminated)  # a time limit is not a terminal
        episode_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            returns.append(episode_return)
            ends.append(step + 1)
            episode_return = 0.0
            obs, _ = env.reset()

        if step >= cfg.learning_starts and step % cfg.train_every == 0:
            idx = np.random.randint(0, min(step + 1, cfg.buffer_size), cfg.batch_size)
            o, o2 = torch.as_tensor(buf_obs[idx]), torch.as_tensor(buf_next[idx])
            a, r = torch.as_tensor(buf_act[idx]), torch.as_tensor(buf_rew[idx])
            d = torch.as_tensor(buf_done[idx])
            with torch.no_grad():
                next_q = q_values(target_net, loss_fn, o2).max(dim=1).values  # (B,)
                td_target = r + cfg.gamma * (1.0 - d) * next_q  # (B,)
            out = q_net(o)
            taken = out[torch.arange(cfg.batch_size), a]  # (B,) values or (B, K) logits
            if loss_fn is None:
                loss = F.mse_loss(taken, td_target)
            elif cfg.loss == "mse_categorical":
                loss = F.mse_loss(loss_fn.value_from_logits(taken), td_target)
            else:
                loss = loss_fn(taken, td_target)
            opt.zero_grad()
            loss.backward()
            if on_update is not None:
                on_update(step, out.detach(), taken.detach(), td_target, d, r, q_net)
            opt.step()
        if step % cfg.target_every == 0:
            target_net.load_state_dict(q_net.state_dict())
    env.close()
    return {"episode_returns": returns, "episode_end_steps": ends}


# %% [markdown]
# Run both losses side by side on a few seeds and compare two measures of each run: its
# **area**, the mean training-episode return over 5k-step windows of environment steps
# averaged over the run (how fast it learned; the measure `benchmarks/README.md` reports), and
# the mean return of the episodes of the last quarter of the run (where it ended). Every
# setting of `Config` that the README's advice mentions has a flag, e.g.
# `--loss hl_gauss --learning-rate 1e-3 --seeds 0 1 2`. In a notebook the command-line
# arguments are ignored.

# %%
QUICK = os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")
WINDOW = 5_000


def area(log: dict[str, list[float]], steps: int, window: int = WINDOW) -> float:
    """Mean over ``window``-step windows of the mean return of the episodes ending in each.

    A window in which no episode ends carries the previous window's value (0 before the first
    episode ends), so every window weighs the same whatever the episodes' lengths.
    """
    ends = np.asarray(log["episode_end_steps"])
    rets = np.asarray(log["episode_returns"], dtype=float)
    value, curve = 0.0, []
    for i in range(max(1, steps // window)):
        ending = (ends > i * window) & (ends <= (i + 1) * window)
        value = float(rets[ending].mean()) if ending.any() else value
        curve.append(value)
    return float(np.mean(curve))


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="single-file DQN on CartPole-v1")
    ap.add_argument("--loss", nargs="+", choices=["mse", "hl_gauss", "mse_categorical"],
                    help="one or more losses (default: mse and hl_gauss)")  # fmt: skip
    ap.add_argument("--seeds", "--seed", nargs="+", type=int,
                    help="one or more seeds (default: 0 1 2; 0 with HLGAUSS_QUICK=1)")  # fmt: skip
    ap.add_argument("--steps", type=int,
                    help="environment steps (default: 50k; 2k with HLGAUSS_QUICK=1)")  # fmt: skip
    ap.add_argument("--learning-rate", type=float, default=Config.learning_rate)
    ap.add_argument("--adam-eps", type=float, default=Config.adam_eps)
    ap.add_argument("--v-min", type=float, default=Config.v_min)
    ap.add_argument("--v-max", type=float, default=Config.v_max)
    ap.add_argument("--num-bins", type=int, default=Config.num_bins)
    ap.add_argument("--sigma-ratio", type=float, default=Config.sigma_ratio)
    ap.add_argument("--padded", action="store_true", help="widen the support with padded_range")
    ap.add_argument("--init-value", type=float, default=Config.init_value,
                    help="start the categorical head's prediction here")  # fmt: skip
    args = ap.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps must be at least 1, got {args.steps}")
    return args


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)
    losses = args.loss or ["mse", "hl_gauss"]
    seeds = args.seeds if args.seeds is not None else ([0] if QUICK else [0, 1, 2])
    steps = args.steps or (2_000 if QUICK else 50_000)
    settings = dict(
        total_steps=steps, learning_starts=min(10_000, steps // 4),
        learning_rate=args.learning_rate, adam_eps=args.adam_eps, v_min=args.v_min,
        v_max=args.v_max, num_bins=args.num_bins, sigma_ratio=args.sigma_ratio,
        padded=args.padded, init_value=args.init_value,
    )  # fmt: skip
    for loss in losses:
        areas, late = [], []
        for seed in seeds:
            log = train(Config(loss=loss, seed=seed, **settings))
            areas.append(area(log, steps))
            rets = [
                r
                for r, e in zip(log["episode_returns"], log["episode_end_steps"])
                if e > 0.75 * steps
            ]
            late.append(float(np.mean(rets)) if rets else float("nan"))
        print(
            f"{loss:>16} at learning rate {args.learning_rate:g}: area {np.mean(areas):6.1f}, "
            f"last-quarter return {np.nanmean(late):6.1f} over seeds {seeds} "
            f"(areas {[round(x, 1) for x in areas]})"
        )


if __name__ == "__main__":
    main([] if "ipykernel" in sys.modules else sys.argv[1:])
