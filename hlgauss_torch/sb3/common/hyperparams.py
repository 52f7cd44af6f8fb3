"""Complete DQN recipes, shared by the demo, the examples, rl-zoo3's files and the benchmarks.

Each function returns a fresh ``dict`` of keyword arguments for :class:`HLGaussDQN`: the
training schedule, the loss, the support (``v_min``, ``v_max``, ``num_bins``) and, with
``tuned=True``, the settings chosen for that loss in that setting, so that
``HLGaussDQN(policy, env, **minatar_dqn_kwargs())`` is the recommended agent.
``tuned=False`` gives the same schedule and support for every loss with the library's
default loss settings: what like-for-like comparisons between losses start from. The
measurements behind each choice are in ``benchmarks/README.md``. The rl-zoo3 files in
``hlgauss_torch/zoo_hyperparams/`` hold the same values (``tests/repo/test_zoo.py`` checks them).
"""

from __future__ import annotations

from typing import Any

from ..._validation import check_choice
from .support import LOSSES

__all__ = ["RECOMMENDED_LOSS", "cartpole_dqn_kwargs", "minatar_dqn_kwargs"]

#: Per (setting, loss): the learning rate the one-factor diagnosis
#: (``benchmarks/rl_diagnose.py``) chose for that loss over the shared schedule's, the same
#: sweep for every loss (results: ``benchmarks/results/rl_diagnose.md``).
_TUNED: dict[tuple[str, str], dict[str, Any]] = {
    ("minatar", "hl_gauss"): dict(learning_rate=3e-3),
    ("minatar", "c51"): dict(learning_rate=3e-3),
    ("minatar", "mse"): dict(learning_rate=1e-3),
}

#: The loss each recipe recommends (the reasons: ``benchmarks/README.md``).
RECOMMENDED_LOSS = {"cartpole": "hl_gauss", "minatar": "mse"}


_SUPPORTS: dict[str, dict[str, Any]] = {
    # CartPole pays 1 a step with gamma = 0.99: returns lie in return_range(0, 1, 0.99)
    "cartpole": dict(v_min=0.0, v_max=100.0, num_bins=51),
    # MinAtar's rewards are 0 or 1 a step; the paper's Atari support
    "minatar": dict(v_min=-10.0, v_max=10.0, num_bins=51),
}


def _recipe(
    setting: str, loss: str | None, tuned: bool, schedule: dict[str, Any]
) -> dict[str, Any]:
    """``schedule`` with ``loss`` (default: the recommended one) and its support and settings."""
    if loss is None:
        loss = RECOMMENDED_LOSS[setting]
    check_choice("loss", loss, LOSSES)
    extra = _TUNED.get((setting, loss), {}) if tuned else {}
    # fused Adam: the optimizer every measured run of these recipes used (and faster on CPU)
    policy_kwargs = {**schedule.pop("policy_kwargs", {}), "optimizer_kwargs": {"fused": True}}
    return {**schedule, "policy_kwargs": policy_kwargs, "loss": loss, **_SUPPORTS[setting], **extra}


def cartpole_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The CartPole-v1 recipe: rl-zoo3's tuned DQN schedule (``hyperparams/dqn.yml``).

    128 gradient steps every 256 environment steps, Adam at 2.3e-3, batch 64, a ``[256, 256]``
    MLP, the target network copied every 10 steps; rl-zoo3 trains for 50k steps. The support is
    ``(0, 100)`` with 51 bins (rewards of 1, ``gamma=0.99``).

    Args:
        loss: One of :data:`hlgauss_torch.sb3.LOSSES`; returned as ``loss``. Default: the
            recommended one here, ``"hl_gauss"``.
        tuned: Add the settings chosen for ``loss`` here (default; none on CartPole);
            ``False`` gives the schedule every loss shares.

    Raises:
        ValueError: For a ``loss`` not in :data:`~hlgauss_torch.sb3.LOSSES`, naming them.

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
    return _recipe("cartpole", loss, tuned, schedule)


def minatar_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The MinAtar recipe, with the paper's Appendix B values where they apply.

    The shared schedule: Adam at 2.5e-4, batch 32, one update every 4 environment steps, a
    target network synced every 1000 steps, epsilon annealed to 0.01 over the first 20 % of
    training, SB3's default ``gamma=0.99``, and the paper's ``[-10, 10]`` support with 51
    bins; use with ``"CnnPolicy"`` (which picks ``MinAtarCNN``). Tuned: Adam at 3e-3 for
    the cross-entropy losses ``"hl_gauss"`` and ``"c51"``, at 1e-3 for ``"mse"``.

    The recommended loss here is ``"mse"``; ``minatar_dqn_kwargs("hl_gauss")`` is
    HL-Gauss's recipe. Runs much longer than 50k steps produce TD targets beyond
    ``[-10, 10]`` (:class:`~hlgauss_torch.sb3.OutOfSupportWarning` says so and suggests a
    support). Why these choices, and how each loss fares at 50k and 250k steps:
    ``benchmarks/README.md``.

    Args:
        loss: One of :data:`hlgauss_torch.sb3.LOSSES`; returned as ``loss``. Default: the
            recommended one here, ``"mse"``.
        tuned: Add the settings chosen for ``loss`` here (default); ``False`` gives the
            schedule every loss shares.

    Raises:
        ValueError: For a ``loss`` not in :data:`~hlgauss_torch.sb3.LOSSES`, naming them.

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
    return _recipe("minatar", loss, tuned, schedule)
