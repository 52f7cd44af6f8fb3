"""Complete DQN recipes, shared by the demo, the examples, rl-zoo3's files and the benchmarks.

Each function returns a fresh ``dict`` of keyword arguments for :class:`HLGaussDQN`: the
training schedule, the loss, the support (``v_min``, ``v_max``, ``num_bins``) and the settings
the evidence in ``benchmarks/`` supports for that loss in that setting, so that
``HLGaussDQN(policy, env, **minatar_dqn_kwargs())`` is the recommended agent.
``tuned=False`` gives the same schedule and support for every loss with the library's
default loss settings: what like-for-like comparisons between losses start from.
"""

from __future__ import annotations

from typing import Any

__all__ = ["cartpole_dqn_kwargs", "minatar_dqn_kwargs"]

#: Per (setting, loss): what the one-factor diagnosis (``benchmarks/rl_diagnose.py``) found
#: better than the shared schedule's value for that loss. The same learning-rate sweep
#: (Adam 2.5e-4, 1e-3 and 3e-3 for every loss; 1e-2 too for MSE and HL-Gauss, worse for both)
#: ran for every loss, and each gets its own best value: the largest area under the learning
#: curve, the last window's return breaking ties within 5 %. On MinAtar
#: (SpaceInvaders and Breakout, 50k steps, 3 seeds) the HL-Gauss cross-entropy needs a larger
#: step than MSE: its area rose by 19 % [14 %, 23 %] from 1e-3 to 3e-3, where MSE's was level
#: (+2 % [-3 %, +8 %]) and its last window fell (-7 % [-13 %, -1 %]). A wider sigma did not help
#: HL-Gauss there (see ``benchmarks/results/rl_diagnose.md``). C51's cross-entropy also did
#: best at 3e-3 (+6 % [-1 %, +14 %] over 1e-3).
_TUNED: dict[tuple[str, str], dict[str, Any]] = {
    ("minatar", "hl_gauss"): dict(learning_rate=3e-3),
    ("minatar", "c51"): dict(learning_rate=3e-3),
    ("minatar", "mse"): dict(learning_rate=1e-3),
    ("minatar", "mse_categorical"): dict(learning_rate=1e-3),
}

#: The loss each recipe recommends: the best measured in that setting. CartPole (rl-zoo3's
#: schedule, 5 seeds): HL-Gauss and Two-Hot learned fastest. MinAtar (50k steps, each loss at
#: its best learning rate): HL-Gauss at 3e-3 was level with MSE at 1e-3 (area +2 % [-4 %, +9 %],
#: last window -10 % [-20 %, +1 %]), as was MSE on the categorical head's expected value; MSE,
#: the simpler of equals, is recommended.
RECOMMENDED_LOSS = {"cartpole": "hl_gauss", "minatar": "mse"}


_SUPPORTS: dict[str, dict[str, Any]] = {
    # CartPole pays 1 a step with gamma = 0.99: returns lie in return_range(0, 1, 0.99)
    "cartpole": dict(v_min=0.0, v_max=100.0, num_bins=51),
    # MinAtar's rewards are 0 or 1 a step; the paper's Atari support
    "minatar": dict(v_min=-10.0, v_max=10.0, num_bins=51),
}


def _recipe(setting: str, loss: str, tuned: bool, schedule: dict[str, Any]) -> dict[str, Any]:
    extra = _TUNED.get((setting, loss), {}) if tuned else {}
    return {**schedule, "loss": loss, **_SUPPORTS[setting], **extra}


def cartpole_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The CartPole-v1 recipe: rl-zoo3's tuned DQN schedule (``hyperparams/dqn.yml``).

    128 gradient steps every 256 environment steps, Adam at 2.3e-3, batch 64, a ``[256, 256]``
    MLP, the target network copied every 10 steps; rl-zoo3 trains for 50k steps. The support is
    ``(0, 100)`` with 51 bins (rewards of 1, ``gamma=0.99``).

    Args:
        loss: One of :data:`hlgauss_torch.sb3.LOSSES`; returned as ``loss``. Default: the
            recommended one here, ``"hl_gauss"``.
        tuned: Add the settings the evidence supports for ``loss`` here (default); ``False``
            gives the schedule every loss shares.

    Examples:
        >>> from hlgauss_torch.sb3 import HLGaussDQN
        >>> kwargs = cartpole_dqn_kwargs()
        >>> kwargs["loss"], kwargs["v_min"], kwargs["v_max"], kwargs["train_freq"]
        ('hl_gauss', 0.0, 100.0, 256)
        >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", **kwargs)
    """
    schedule = dict(
        learning_rate=2.3e-3,
        batch_size=64,
        buffer_size=100_000,
        learning_starts=1000,
        gamma=0.99,
        target_update_interval=10,
        train_freq=256,
        gradient_steps=128,
        exploration_fraction=0.16,
        exploration_final_eps=0.04,
        policy_kwargs=dict(net_arch=[256, 256]),
    )
    return _recipe("cartpole", loss or RECOMMENDED_LOSS["cartpole"], tuned, schedule)


def minatar_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The MinAtar recipe, with the paper's Appendix B values where they apply.

    The shared schedule: Adam at 2.5e-4, batch 32, one update every 4 environment steps, a
    target network synced every 1000 steps, epsilon annealed to 0.01 over the first 20 % of
    training, SB3's default ``gamma=0.99``, and the paper's ``[-10, 10]`` support with 51
    bins; use with ``"CnnPolicy"`` (which picks ``MinAtarCNN``). Tuned: Adam at 3e-3 for
    the cross-entropy losses ``"hl_gauss"`` and ``"c51"``, at 1e-3 for ``"mse"`` and
    ``"mse_categorical"``.

    The recommended loss here is ``"mse"``: at this scale (MinAtar's small CNN, 50k steps),
    with each loss at its own best learning rate, HL-Gauss was level with MSE but not better,
    and MSE on the categorical head was level with both (``benchmarks/README.md``, "Why
    HL-Gauss loses at small scale"). ``minatar_dqn_kwargs("hl_gauss")`` is HL-Gauss's best
    recipe here: keep its learning rate, 12x the shared schedule's and 3x MSE's.

    Tested at 250k steps on four MinAtar games too (``benchmarks/rl_long.py``, 5 seeds a
    game): HL-Gauss learned modestly faster than MSE (a larger area on three games,
    P(HL-Gauss > MSE) 0.72 [0.59, 0.84]) and ended level with it; C51 at 3e-3 fell far
    behind on Asterix and Freeway. For runs that long pass ``learning_rate=1e-3`` with
    ``"c51"`` (area +37 % [+28 %, +49 %] over 3e-3, still behind MSE); the recipe keeps 3e-3
    because every loss's learning rate was chosen by the same 50k-step sweep. From about 70k
    steps on the targets outgrow ``[-10, 10]`` (:class:`~hlgauss_torch.sb3.OutOfSupportWarning`);
    ``v_max=20.0, num_bins=76`` (the same bin width) covered them and raised HL-Gauss's area
    by 7 % [+3 %, +12 %]. A learning-rate check at 250k steps (2 of 3 seeds a game so far)
    found 1e-3 best for every loss there, with HL-Gauss 32 % ahead of MSE in area.

    Args:
        loss: One of :data:`hlgauss_torch.sb3.LOSSES`; returned as ``loss``. Default: the
            recommended one here, ``"mse"``.
        tuned: Add the settings the evidence supports for ``loss`` here (default); ``False``
            gives the schedule every loss shares.

    Examples:
        >>> kwargs = minatar_dqn_kwargs()
        >>> kwargs["loss"], kwargs["train_freq"], kwargs["v_min"], kwargs["v_max"]
        ('mse', 4, -10.0, 10.0)
        >>> minatar_dqn_kwargs("hl_gauss")["learning_rate"]
        0.003
    """
    schedule = dict(
        learning_rate=2.5e-4,
        batch_size=32,
        buffer_size=100_000,
        learning_starts=5000,
        gamma=0.99,
        target_update_interval=1000,
        train_freq=4,
        gradient_steps=1,
        exploration_fraction=0.2,
        exploration_final_eps=0.01,
    )
    return _recipe("minatar", loss or RECOMMENDED_LOSS["minatar"], tuned, schedule)
