"""Why does HL-Gauss lose to MSE on MinAtar at small scale? One-factor-at-a-time diagnosis.

Each *variant* changes one setting of today's MinAtar recipe (``minatar_dqn_kwargs()``, 51 bins
on ``[-10, 10]``, ``sigma / bin width = 0.75``) for one loss; MSE gets the same learning-rate,
Adam-eps and target-sync sweep as HL-Gauss, so no loss is tuned more than another. Games:
MinAtar SpaceInvaders and Breakout, 3 seeds, 50k environment steps (``--steps``).

Besides every training episode, each run logs every ``DIAG_EVERY`` steps, on a fresh replay
sample (no gradient step is taken for it):

- ``entropy``: entropy (nats) of the predicted distribution of the taken action (categorical
  heads only);
- ``terminal_q_error``: mean ``Q(s, a) - r`` over terminal transitions in the sample, where the
  realised return is exactly ``r`` (positive: the agent over-values the moves that end the game);
- ``action_gap``: mean gap between the best and second-best action values;
- ``grad_norm``: the norm of the loss's gradient over all parameters on that sample.

Reported per run: the area under the learning curve taken over environment steps (the mean,
over fixed ``WINDOW``-step windows, of the mean return of the episodes ending in the window;
a window where none ends carries the previous one's value), and the last window's mean return.
Per variant and factor: the effect against the same loss's default, relative to that default's
area on the game, averaged over games, with a 95 % stratified bootstrap CI over seeds (10,000
replicates).

Run: ``python -m benchmarks.rl_diagnose [--quick] [--workers 2]``. Resumable: each finished
(game, variant, seed) run is saved under ``results/rl_diagnose/raw`` and skipped next time.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np

from benchmarks._common import (
    WINDOW,
    RawStore,
    environment,
    family,
    quick_mode,
    run_pool,
    window_curve,
    write_outputs,
)

if TYPE_CHECKING:
    from benchmarks._ablation_dqn import DQNLoss
    from hlgauss_torch.sb3 import HLGaussDQN

GAMES = ("MinAtar/SpaceInvaders-v1", "MinAtar/Breakout-v1")
DIAG_EVERY = 2_500
FULL_STEPS = 50_000
QUICK_STEPS = 1_500
BOOTSTRAP_REPS = 10_000

# name -> (loss, factor, overrides of the HLGaussDQN keyword arguments), in the order they
# run within a seed (most telling first). ``support="padded"``
# widens [-10, 10] with padded_range; the other keys go to HLGaussDQN as they are.
VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "mse": ("mse", "default", {}),
    "hl_gauss": ("hl_gauss", "default", {}),
    "mse_categorical": ("mse_categorical", "representation vs loss", {}),
    "c51": ("c51", "default", {}),
    # the long run's speed-up, checked to be the same algorithm: 4 environments stepped
    # together with train_freq 1 (one update per 4 transitions, as with 1 env and train_freq 4)
    "hl_gauss_vec4": ("hl_gauss", "vectorised envs", {"n_envs": 4}),
    "mse_vec4": ("mse", "vectorised envs", {"n_envs": 4}),
    "hl_gauss_lr1e-3": ("hl_gauss", "learning rate", {"learning_rate": 1e-3}),
    "mse_lr1e-3": ("mse", "learning rate", {"learning_rate": 1e-3}),
    "mse_categorical_lr1e-3": ("mse_categorical", "learning rate", {"learning_rate": 1e-3}),
    # HL-Gauss gained more from 1e-3 than MSE did: does a still larger step close the gap?
    "hl_gauss_lr3e-3": ("hl_gauss", "learning rate", {"learning_rate": 3e-3}),
    "mse_lr3e-3": ("mse", "learning rate", {"learning_rate": 3e-3}),
    "hl_gauss_lr1e-2": ("hl_gauss", "learning rate", {"learning_rate": 1e-2}),
    "mse_lr1e-2": ("mse", "learning rate", {"learning_rate": 1e-2}),
    "mse_categorical_lr3e-3": ("mse_categorical", "learning rate", {"learning_rate": 3e-3}),
    # C51 goes into the long run too, so it gets the same learning-rate sweep
    "c51_lr1e-3": ("c51", "learning rate", {"learning_rate": 1e-3}),
    "c51_lr3e-3": ("c51", "learning rate", {"learning_rate": 3e-3}),
    "hl_gauss_sigma4": ("hl_gauss", "sigma / bin width", {"sigma_ratio": 4.0}),
    "hl_gauss_sigma2": ("hl_gauss", "sigma / bin width", {"sigma_ratio": 2.0}),
    "hl_gauss_eps3.125e-4": ("hl_gauss", "Adam eps", {"adam_eps": 3.125e-4}),
    "mse_eps3.125e-4": ("mse", "Adam eps", {"adam_eps": 3.125e-4}),
    "hl_gauss_sync8000": ("hl_gauss", "target sync", {"target_update_interval": 8_000}),
    "mse_sync8000": ("mse", "target sync", {"target_update_interval": 8_000}),
    "hl_gauss_lr6.25e-5": ("hl_gauss", "learning rate", {"learning_rate": 6.25e-5}),
    "mse_lr6.25e-5": ("mse", "learning rate", {"learning_rate": 6.25e-5}),
    "hl_gauss_padded": ("hl_gauss", "support padded", {"support": "padded"}),
}
# the default every variant of a loss is compared with
BASELINE = {"mse": "mse", "hl_gauss": "hl_gauss", "mse_categorical": "hl_gauss", "c51": "c51"}
#: each loss's step from 1e-3 to 3e-3, where HL-Gauss kept gaining and MSE did not
EXTRA_PAIRS = (("hl_gauss_lr3e-3", "hl_gauss_lr1e-3"), ("mse_lr3e-3", "mse_lr1e-3"))


Spec = tuple[str, str, dict[str, Any]]


def config(
    variant: str, quick: bool, game: str = GAMES[0], spec: Spec | None = None
) -> tuple[str, dict[str, Any], int]:
    """The loss, the ``HLGaussDQN`` keyword arguments and the step budget of one variant.

    ``spec`` is ``(loss, factor, overrides)`` (default ``VARIANTS[variant]``). Overrides go to
    ``HLGaussDQN`` as they are, except: ``recipe="tuned"`` (start from the loss's shipped
    recipe, ``minatar_dqn_kwargs(loss)`` or ``cartpole_dqn_kwargs(loss)``, instead of the
    schedule every loss shares), ``support="padded"`` (widen the support with
    ``padded_range``), ``adam_eps`` (Adam's eps), ``cnn_width`` (MinAtarCNN's channels and
    features times this factor), ``n_envs`` (that many environments stepped together, with
    ``train_freq`` divided by it so that the updates per transition stay the same) and
    ``reward_noise`` (handled by :func:`run_one`).
    """
    from benchmarks._ablation_dqn import cartpole_dqn_kwargs, minatar_dqn_kwargs
    from hlgauss_torch import padded_range

    loss, _, overrides = spec or VARIANTS[variant]
    # the schedule and support every loss shares (what the diagnosis varies one factor of),
    # or the loss's shipped recipe
    recipe = cartpole_dqn_kwargs if game.startswith("CartPole") else minatar_dqn_kwargs
    over = dict(overrides)
    cfg: dict[str, Any] = recipe(loss, tuned=over.pop("recipe", None) == "tuned")
    del cfg["loss"]
    over.pop("reward_noise", None)
    if over.pop("support", None) == "padded":
        cfg["v_min"], cfg["v_max"] = padded_range(cfg["v_min"], cfg["v_max"], 51, sigma_ratio=0.75)
    pk = dict(cfg.get("policy_kwargs") or {})
    eps = over.pop("adam_eps", None)
    if eps is not None:
        pk["optimizer_kwargs"] = dict(pk.get("optimizer_kwargs") or {}, eps=eps)
    width = over.pop("cnn_width", None)
    if width not in (None, 1):  # width 1 is MinAtarCNN's default: the same network
        pk["features_extractor_kwargs"] = dict(n_channels=16 * width, features_dim=128 * width)
    if pk:
        cfg["policy_kwargs"] = pk
    n_envs = over.pop("n_envs", 1)
    if n_envs > 1:
        # n_envs transitions a vectorised step: the same updates per transition and the same
        # target sync in transitions (SB3 divides its interval by n_envs itself)
        if cfg["train_freq"] % n_envs:
            raise ValueError(f"n_envs={n_envs} must divide train_freq={cfg['train_freq']}")
        cfg["train_freq"] //= n_envs
        cfg["n_envs"] = n_envs
    cfg.update(over)
    steps = QUICK_STEPS if quick else FULL_STEPS
    if quick:
        cfg.update(learning_starts=200, target_update_interval=100)
        if game.startswith("CartPole"):
            cfg.update(train_freq=16, gradient_steps=8)
    return loss, cfg, steps


class NoisyReward(gym.RewardWrapper):
    """Adds ``Uniform(-scale / 2, scale / 2)`` noise to every reward the agent sees.

    The paper's ``Uniform(0, eta)`` (§5.2.1) less its mean ``eta / 2``: the same spread, without
    shifting every discounted return by ``eta / (2 (1 - gamma))`` (50 at ``eta = 1``), which
    would push the returns out of a fixed support (``[-10, 10]`` on MinAtar) and reward
    survival for its own sake, two effects other than noise. Wrap outside ``Monitor``, so the
    logged episode returns stay the environment's own.
    """

    def __init__(self, env: gym.Env, scale: float, seed: int) -> None:
        super().__init__(env)
        self.scale = scale
        self.rng = np.random.default_rng(seed)

    def reward(self, reward: SupportsFloat) -> float:
        return float(reward) + float(self.rng.uniform(-self.scale / 2, self.scale / 2))


def learning_record(
    returns: list[float], ends: list[int], steps: int, window: int, **fields: Any
) -> dict[str, Any]:
    """A run's record: ``fields``, every episode, and its area and last window over steps."""
    curve = window_curve(returns, ends, steps, window)
    return dict(
        **fields,
        steps=steps,
        area=float(curve.mean()),
        final_window=float(curve[-1]),
        window_curve=curve.tolist(),
        episode_returns=returns,
        episode_end_steps=ends,
    )


def _diagnostics(model: Any, batch_size: int = 512) -> dict[str, float]:
    """Entropy, terminal Q error, action gap and gradient norm on one replay sample."""
    import torch as th

    from hlgauss_torch import functional as F

    # the replay buffer samples with numpy's global generator: keep the training's stream
    state = np.random.get_state()
    data = model.replay_buffer.sample(batch_size)
    np.random.set_state(state)
    discounts = data.discounts if data.discounts is not None else model.gamma
    params = [p for p in model.policy.parameters() if p.requires_grad]
    loss, _, logits = model._loss(
        data.observations,
        data.actions,
        data.next_observations,
        data.rewards,
        data.dones,
        discounts,
    )
    grads = th.autograd.grad(loss, params, allow_unused=True)
    grad_norm = th.linalg.vector_norm(th.stack([g.norm() for g in grads if g is not None]))
    with th.no_grad():
        q = model.q_net(data.observations)  # (B, A)
        q_taken = q.gather(1, data.actions.long()).squeeze(1)
        top2 = q.topk(2, dim=1).values
        done = data.dones.squeeze(1) > 0.5
        term_err = (q_taken - data.rewards.squeeze(1))[done]
        out = {
            "grad_norm": float(grad_norm),
            "action_gap": float((top2[:, 0] - top2[:, 1]).mean()),
            "terminal_q_error": float(term_err.mean()) if term_err.numel() else float("nan"),
            "terminal_count": int(done.sum()),
            "q_mean": float(q_taken.mean()),
        }
        if logits is not None:
            out["entropy"] = float(F.categorical_entropy(logits).mean())
    return out


def run_one(job: tuple[Any, ...]) -> tuple[str, dict[str, Any]]:
    """Trains one ``(game, variant, seed, quick, steps[, spec])`` and returns its record."""
    game, variant, seed, quick, steps_override = job[:5]
    spec: Spec = job[5] if len(job) > 5 else VARIANTS[variant]
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from benchmarks._ablation_dqn import AblationDQN as HLGaussDQN
    from benchmarks.rl_compare import make_env

    torch.set_num_threads(1)
    loss, cfg, steps = config(variant, quick, game, spec)
    steps = steps_override or steps
    noise = spec[2].get("reward_noise")
    diag: list[dict[str, float]] = []
    every = DIAG_EVERY if not quick else 250

    n_envs = cfg.pop("n_envs", 1)
    episodes: list[tuple[float, int]] = []

    class Diagnose(BaseCallback):
        def _init_callback(self) -> None:
            self.next_diag = every

        def _on_step(self) -> bool:
            t = self.num_timesteps
            if t >= self.next_diag:
                self.next_diag += every
                if t > cast("HLGaussDQN", self.model).learning_starts:
                    diag.append({"step": t, **_diagnostics(self.model)})
            for info in self.locals["infos"]:
                if "episode" in info:  # Monitor's record of an episode that just ended
                    episodes.append((float(info["episode"]["r"]), t))
            return True

    def make(i: int = 0) -> Any:
        env = Monitor(make_env(game))
        # each environment draws its own noise (the first the same as a single one's)
        return env if not noise else NoisyReward(env, noise, seed + 10_000 * i)

    policy = "MlpPolicy" if game.startswith("CartPole") else "CnnPolicy"
    makers: list[Callable[[], gym.Env]] = [functools.partial(make, i) for i in range(n_envs)]
    agent_env = make() if n_envs == 1 else DummyVecEnv(makers)
    model = HLGaussDQN(policy, agent_env, loss=cast("DQNLoss", loss), seed=seed, **cfg)
    start = time.perf_counter()
    model.learn(steps, callback=Diagnose())
    wall = time.perf_counter() - start
    # how often the TD targets left the support: the train() calls where more than 1 % of
    # them did (what OutOfSupportWarning counts) and the range they spanned
    monitor = model.out_of_support
    support = (
        {}
        if monitor is None
        else {
            "calls_over_1pct": monitor.offending_calls,
            "updates": model._n_updates,
            "target_range": list(monitor.target_range),
            "support": [model.v_min, model.v_max],
        }
    )
    returns = [r for r, _ in episodes]
    ends = [t for _, t in episodes]
    if n_envs > 1:
        cfg["n_envs"] = n_envs
    record = learning_record(
        returns,
        ends,
        steps,
        WINDOW if not quick else 500,
        game=game,
        variant=variant,
        loss=loss,
        factor=spec[1],
        seed=seed,
        diagnostics=diag,
        out_of_support=support,
        wall_s=wall,
        hyperparameters={k: str(v) for k, v in cfg.items()} | {"overrides": str(spec[2])},
    )
    return f"{game.replace('/', '_')}__{variant}__{seed}", record


def _effect_ci(
    variant_runs: dict[str, np.ndarray], base_runs: dict[str, np.ndarray], reps: int
) -> tuple[float, float, float]:
    """Mean over games of (variant - default) / default's mean, with a stratified bootstrap."""
    rng = np.random.default_rng(0)
    games = sorted(set(variant_runs) & set(base_runs))

    def stat(vs: list[np.ndarray], bs: list[np.ndarray]) -> float:
        return float(
            np.mean([(v.mean() - b.mean()) / max(abs(b.mean()), 1e-8) for v, b in zip(vs, bs)])
        )

    point = stat([variant_runs[g] for g in games], [base_runs[g] for g in games])
    boot = np.empty(reps)
    for i in range(reps):
        vs = [rng.choice(variant_runs[g], variant_runs[g].size) for g in games]
        bs = [rng.choice(base_runs[g], base_runs[g].size) for g in games]
        boot[i] = stat(vs, bs)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return point, float(lo), float(hi)


def _diag_mean(runs: list[dict[str, Any]], key: str, last_frac: float = 0.5) -> float:
    """Mean of a diagnostic over the second half of training, over runs."""
    vals = []
    for r in runs:
        d = [x[key] for x in r["diagnostics"] if key in x]
        d = d[int(len(d) * last_frac) :]
        d = [v for v in d if np.isfinite(v)]
        if d:
            vals.append(np.mean(d))
    return float(np.mean(vals)) if vals else float("nan")


def _sem(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0


def summarise(
    records: list[dict[str, Any]],
    reps: int,
    variants: dict[str, tuple[str, str, dict[str, Any]]] = VARIANTS,
    baseline: dict[str, str] = BASELINE,
    games: tuple[str, ...] = GAMES,
    title: str = "Why HL-Gauss loses at small scale: one-factor diagnosis (MinAtar, DQN)",
    window: int = WINDOW,
    extra_pairs: tuple[tuple[str, str], ...] = (),
) -> tuple[dict[str, Any], str]:
    """Per-game table of every variant and the factor -> effect table, as data and markdown.

    ``extra_pairs`` are ``(variant, compared with)`` rows added to the effect table, e.g. a
    combination of factors against MSE at its best.
    """
    games = tuple(g for g in games if any(r["game"] == g for r in records))
    lines = [
        f"# {title}",
        "",
        f"Area = mean over {window}-step windows of the windows' mean episode return; final = "
        "last window. Mean ± s.e.m. over seeds (n). Diagnostics: means over the second half "
        "of training (entropy in nats; terminal Q error = Q(s, a) - r on terminal "
        "transitions; action gap and gradient norm on a replay sample).",
        "",
    ]
    diag_keys = ("entropy", "terminal_q_error", "action_gap", "grad_norm")
    per: dict[str, Any] = {}
    for g in games:
        lines += [
            f"## {g}",
            "",
            "| variant | factor | area | final window | entropy | terminal Q error | action gap "
            "| grad norm |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for v in variants:
            runs = [r for r in records if r["game"] == g and r["variant"] == v]
            if not runs:
                continue
            a = np.array([r["area"] for r in runs])
            f = np.array([r["final_window"] for r in runs])
            d = {k: _diag_mean(runs, k) for k in diag_keys}
            per.setdefault(g, {})[v] = dict(area=a.tolist(), final=f.tolist(), **d)
            lines.append(
                f"| {v} | {variants[v][1]} | {a.mean():.2f} ± {_sem(a):.2f} (n={a.size}) | "
                f"{f.mean():.2f} ± {_sem(f):.2f} | {d['entropy']:.2f} | "
                f"{d['terminal_q_error']:.2f} | {d['action_gap']:.3f} | {d['grad_norm']:.2f} |"
            )
        lines.append("")
    effects: dict[str, Any] = {}
    fams = tuple(dict.fromkeys(family(g) for g in games))
    for fam in fams:
        fam_games = tuple(g for g in games if family(g) == fam)
        table, effects[fam] = _effect_table(
            records, reps, variants, baseline, fam_games, extra_pairs
        )
        heading = "mean over games" if len(fams) == 1 else f"{fam}, mean over its games"
        lines += [
            f"## Factor -> effect on the area (relative to the same loss's default, {heading})",
            "",
            *table,
            "",
        ]
    return {"per_game": per, "effects": effects}, "\n".join(lines)


def _effect_table(
    records: list[dict[str, Any]],
    reps: int,
    variants: dict[str, tuple[str, str, dict[str, Any]]],
    baseline: dict[str, str],
    games: tuple[str, ...],
    extra_pairs: tuple[tuple[str, str], ...] = (),
) -> tuple[list[str], dict[str, Any]]:
    """The factor -> effect rows over ``games`` (one family), as markdown lines and data."""
    lines = [
        f"95 % stratified bootstrap CI over seeds ({reps} replicates), shown where both sides "
        "have at least 3 seeds a game (`seeds` is the fewest). `compared with` names each "
        "row's reference: for a variant, its own loss's default; for each loss's default "
        "and `mse_categorical`, MSE's default; for a variant whose change MSE also ran, "
        "that MSE variant; last, the pairs the sweep adds (e.g. a loss at its best against "
        "MSE at its best).",
        "",
        "| variant | factor | compared with | seeds | effect on area | effect on final window |",
        "|---|---|---|---:|---:|---:|",
    ]
    effects: dict[str, Any] = {}

    def runs_of(v: str, key: str) -> dict[str, np.ndarray]:
        out = {}
        for g in games:
            x = np.array([r[key] for r in records if r["game"] == g and r["variant"] == v])
            if x.size:
                out[g] = x
        return out

    # each variant against its loss's default, then each loss against MSE: defaults, and
    # variants that change the same factor the same way (same label) for both
    mse = baseline.get("mse", "mse")
    pairs = [(v, baseline[variants[v][0]]) for v in variants if v != baseline[variants[v][0]]]
    pairs += [(v, mse) for v in baseline.values() if v != mse]
    pairs += [("mse_categorical", mse)]
    for v, (loss, factor, over) in variants.items():
        twins = [m for m, sp in variants.items() if sp[0] == "mse" and sp[1:] == (factor, over)]
        if loss != "mse" and twins and v not in baseline.values():
            pairs.append((v, twins[0]))
    pairs += [(v, b) for v, b in extra_pairs if v in variants and b in variants]
    for v, b in dict.fromkeys(pairs):
        if not runs_of(v, "area") or not runs_of(b, "area"):
            continue
        ea = _effect_ci(runs_of(v, "area"), runs_of(b, "area"), reps)
        ef = _effect_ci(runs_of(v, "final_window"), runs_of(b, "final_window"), reps)
        n = min(
            min(x.size for x in runs_of(v, "area").values()),
            min(x.size for x in runs_of(b, "area").values()),
        )
        effects[f"{v}_vs_{b}"] = {"area": ea, "final": ef, "min_seeds": n}
        # with fewer than 3 seeds a side the bootstrap interval says next to nothing
        ci = (
            (lambda e: f"{e[0]:+.0%} [{e[1]:+.0%}, {e[2]:+.0%}]")
            if n >= 3
            else (lambda e: f"{e[0]:+.0%}")
        )
        lines.append(f"| {v} | {variants[v][1]} | {b} | {n} | {ci(ea)} | {ci(ef)} |")
    return lines, effects


def plot(
    records: list[dict[str, Any]], path: Any, games: tuple[str, ...], shown: tuple[str, ...]
) -> None:
    """Learning curves, entropy and terminal Q error over steps, one column a game."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    games = tuple(g for g in games if any(r["game"] == g for r in records))
    keys = ("window_curve", "entropy", "terminal_q_error")
    fig, axes = plt.subplots(len(keys), len(games), figsize=(4.2 * len(games), 8), squeeze=False)
    for j, g in enumerate(games):
        # one colour a variant in every panel, also where a variant has no line (MSE has
        # no entropy): the colour cycle alone would shift the colours against the legend
        for n, v in enumerate(shown):
            colour = f"C{n % 10}"
            runs = [r for r in records if r["game"] == g and r["variant"] == v]
            if not runs:
                continue
            c = np.mean([r["window_curve"] for r in runs], 0)
            x = (np.arange(c.size) + 1) * runs[0]["steps"] / c.size
            axes[0][j].plot(x, c, label=v, color=colour)
            for i, k in enumerate(keys[1:], start=1):
                pts = [(d["step"], d[k]) for r in runs for d in r["diagnostics"] if k in d]
                if pts:
                    s, y = np.array(pts).T
                    us = np.unique(s)
                    axes[i][j].plot(us, [np.nanmean(y[s == u]) for u in us], label=v, color=colour)
        axes[0][j].set_title(g.replace("MinAtar/", ""), fontsize=10)
        for i, k in enumerate(keys):
            axes[i][j].set_ylabel(k.replace("_", " "))
        axes[-1][j].set_xlabel("env steps")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _identity(
    game: str, seed: int, steps: int, loss: str, hyper: dict[str, str]
) -> tuple[Any, ...]:
    """What makes two runs the same run: everything but the variant's name and factor."""
    import ast

    over = ast.literal_eval(hyper.get("overrides", "{}"))
    settings = tuple(sorted((k, v) for k, v in hyper.items() if k != "overrides"))
    return game, seed, steps, loss, settings, float(over.get("reward_noise") or 0.0)


def _reuse_runs(
    store: RawStore, todo: list[tuple[Any, ...]], sources: tuple[str, ...], quick: bool
) -> list[tuple[Any, ...]]:
    """Copies into ``store`` the jobs of ``todo`` that a sweep in ``sources`` already ran.

    Returns the jobs still to train.
    """
    if not sources or not todo:
        return todo
    found: dict[tuple[Any, ...], tuple[str, dict[str, Any]]] = {}
    for src in sources:
        for r in RawStore(src, quick).load_all():
            key = _identity(r["game"], r["seed"], r["steps"], r["loss"], r["hyperparameters"])
            found.setdefault(key, (src, r))
    left = []
    for job in todo:
        game, variant, seed, _, budget, spec = job
        loss, cfg, steps = config(variant, quick, game, spec)
        hyper = {k: str(v) for k, v in cfg.items()} | {"overrides": str(spec[2])}
        hit = found.get(_identity(game, seed, budget or steps, loss, hyper))
        if hit is None:
            left.append(job)
            continue
        src, r = hit
        copy = dict(r, variant=variant, factor=spec[1], hyperparameters=hyper)
        copy["reused_from"] = f"{src}: {r['variant']} seed {r['seed']}"
        store.save(f"{game.replace('/', '_')}__{variant}__{seed}", copy)
    return left


def aggregate_losses(
    records: list[dict[str, Any]],
    baseline: dict[str, str],
    games: tuple[str, ...],
    quick: bool,
    reps: int,
) -> tuple[dict[str, Any], list[str]]:
    """Per family, IQM and probability of improvement of each loss's default variant.

    Uses the seeds every default has finished on every game of the family (seed-major sweeps
    finish whole seeds first), so an unfinished sweep still compares like with like.
    """
    from benchmarks.rl_compare import family_aggregate, random_score

    defaults = tuple(dict.fromkeys(baseline.values()))
    randoms = {g: random_score(g, 3 if quick else 20) for g in games}
    out: dict[str, Any] = {"random_scores": randoms}
    lines: list[str] = []
    for fam in dict.fromkeys(family(g) for g in games):
        fam_games = tuple(g for g in games if family(g) == fam)
        done = {
            (g, v): {r["seed"] for r in records if r["game"] == g and r["variant"] == v}
            for g in fam_games
            for v in defaults
        }
        seeds = 0
        while all(seeds in s for s in done.values()):
            seeds += 1
        if seeds == 0:
            continue
        runs = [r for r in records if r["seed"] < seeds]
        out[fam], text = family_aggregate(
            runs,
            fam_games,
            randoms,
            seeds,
            reps,
            fam,
            losses=defaults,
            metrics=(("area", "area", "area"), ("final_window", "final", "last window")),
            against="hl_gauss",
            key="variant",
        )
        lines += text
    return out, lines


def sweep(
    name: str,
    variants: dict[str, Spec],
    baseline: dict[str, str],
    games: tuple[str, ...],
    title: str,
    argv: list[str] | None = None,
    seeds: int = 3,
    shown: tuple[str, ...] | None = None,
    quick_variants: tuple[str, ...] | None = None,
    steps: int | None = None,
    doc: str = __doc__,
    reuse: tuple[str, ...] = (),
    aggregate: bool = False,
    extra_pairs: tuple[tuple[str, str], ...] = (),
) -> None:
    """Command line of a one-factor sweep: runs the missing (game, variant, seed), then reports.

    Each finished run is saved under ``results/<name>/raw`` (a local cache) and skipped next
    time; every run is then kept in ``results/<name>/runs.jsonl.xz`` (``RawStore``), from
    which ``--no-train`` also summarises a fresh clone, and the aggregates go to
    ``results/<name>.{json,md,png}`` (``<name>_quick`` in quick mode). An invocation for a
    subset (``--seeds``, ``--variants`` or ``--steps`` other than the sweep's own) writes
    ``results/<name>_partial.*`` instead, beside the complete summary. A missing
    run that one of the sweeps named in ``reuse`` already made with exactly the same game, seed,
    step budget, loss and settings is copied from there (its record says ``reused_from``)
    instead of being trained again. With ``aggregate`` the report adds, per benchmark family,
    the IQM of normalised area and last window of each loss's default and the probability
    that HL-Gauss's beats each other's (``aggregate_losses``). ``extra_pairs`` are
    ``(variant, compared with)`` rows added to the effect table (:func:`summarise`).
    """
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--variants", nargs="*", default=None, help="a subset of the variants")
    ap.add_argument("--no-train", action="store_true", help="only summarise saved runs")
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    n_seeds = args.seeds or (1 if quick else seeds)
    quick_default = quick_variants or tuple(dict.fromkeys(baseline.values()))
    chosen = list(args.variants or (quick_default if quick else variants))
    games = games[:1] if quick else games
    store = RawStore(name, quick)
    # seed-major, then the defaults first: an interrupted sweep still compares like with like
    order = sorted(chosen, key=lambda v: v not in baseline.values())
    budget = args.steps or (None if quick else steps)
    jobs = [
        (g, v, s, quick, budget, variants[v]) for s in range(n_seeds) for v in order for g in games
    ]
    saved = {(r["game"], r["variant"], r["seed"]): r for r in store.load_all()}

    def current(r: dict[str, Any] | None) -> bool:
        # a run saved under another definition of its variant (e.g. a recipe that changed
        # since) is run again; runs saved before the overrides were recorded are kept
        recorded = None if r is None else r["hyperparameters"].get("overrides")
        return r is not None and recorded in (None, str(variants[r["variant"]][2]))

    todo = [] if args.no_train else [j for j in jobs if not current(saved.get(j[:3]))]
    todo = _reuse_runs(store, todo, reuse, quick)
    # the whole sweep as planned, whatever subset this invocation was asked for
    full_seeds = 1 if quick else seeds
    plan = [
        (g, v, s)
        for s in range(full_seeds)
        for v in (quick_default if quick else variants)
        for g in games
    ]
    complete = (
        set(chosen) == set(quick_default if quick else variants)
        and n_seeds == full_seeds
        and args.steps in (None, steps)
    )
    start = time.perf_counter()
    run_pool(store, run_one, todo, args.workers, f"{name} runs")
    records = [
        r for r in store.load_all() if r["seed"] < n_seeds and r["variant"] in chosen and current(r)
    ]
    summary, table = summarise(
        records,
        200 if quick else BOOTSTRAP_REPS,
        variants={v: variants[v] for v in chosen},
        baseline=baseline,
        games=games,
        title=title,
        extra_pairs=extra_pairs,
    )
    if aggregate:
        reps = 200 if quick else BOOTSTRAP_REPS
        ran = {k: v for k, v in baseline.items() if v in chosen}
        summary["aggregate"], lines = aggregate_losses(records, ran, games, quick, reps)
        table += "\n" + "\n".join(lines)
    saved = {(r["game"], r["variant"], r["seed"]): r for r in store.load_all()}
    command = f"python -m benchmarks.{name} --no-train"
    payload = {
        "script": f"benchmarks/{name}.py",
        "command": command,
        "plan": {"planned": len(plan), "done": sum(current(saved.get(k)) for k in plan)},
        "config": {
            "games": games,
            "variants": {v: variants[v] for v in chosen},
            "seeds": n_seeds,
            "window": WINDOW,
            "diag_every": DIAG_EVERY,
            "per_variant": {
                g: {
                    v: {k: str(x) for k, x in config(v, quick, g, variants[v])[1].items()}
                    for v in chosen
                }
                for g in games
            },
        },
        "environment": environment(),
        "summary": summary,
        "runs": records,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    stem = write_outputs(name, quick, payload, table, store, complete=complete, command=command)
    plot(records, stem.with_suffix(".png"), games, shown or tuple(chosen))
    print(table)


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.rl_diagnose``: the one-factor diagnosis on two MinAtar games."""
    sweep(
        "rl_diagnose",
        VARIANTS,
        BASELINE,
        GAMES,
        "Why HL-Gauss loses at small scale: one-factor diagnosis (MinAtar, DQN)",
        argv,
        shown=("mse", "hl_gauss", "mse_categorical", "c51", "hl_gauss_lr1e-3", "mse_lr1e-3"),
        extra_pairs=EXTRA_PAIRS,
    )


if __name__ == "__main__":
    main()
