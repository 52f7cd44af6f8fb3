"""rl-zoo3 launcher: rl-zoo3's own CLI with ``hlgauss_dqn``, ``hlgauss_ppo`` and ``hlgauss_sac``.

Needs the optional extra ``[zoo]`` (rl_zoo3 and the modules it imports without declaring
them: ``requests``, ``seaborn`` and ``scipy`` for its plots; ``pygame`` for ``record_video``
on classic-control environments, ``tensorboard`` for ``--tensorboard-log``):
``pip install -e ".[zoo]"`` from a checkout. ``python -m hlgauss_torch.zoo --help`` lists the
commands (:func:`usage`); a missing module is reported with the extra to install.
:func:`register` adds :class:`~hlgauss_torch.sb3.HLGaussDQN`,
:class:`~hlgauss_torch.sb3.HLGaussPPO` and :class:`~hlgauss_torch.sb3.HLGaussSAC` to
rl-zoo3's algorithm table (``rl_zoo3.ALGOS``) and to its hyper-parameter samplers (those of
``dqn``, ``ppo`` and ``sac``, for ``-optimize``); :func:`main` then runs rl-zoo3's command
line unchanged, pointing ``train`` at the hyper-parameter files shipped in
``hlgauss_torch/zoo_hyperparams/`` unless ``-conf``/``--conf-file`` is given::

    python -m hlgauss_torch.zoo train --algo hlgauss_dqn --env CartPole-v1
    python -m hlgauss_torch.zoo enjoy --algo hlgauss_dqn --env CartPole-v1 -f logs/
    python -m hlgauss_torch.zoo train --algo hlgauss_dqn --env CartPole-v1 -optimize -n 20000
    python -m hlgauss_torch.zoo record_video --algo hlgauss_dqn --env CartPole-v1 -f logs/

Commands: rl-zoo3's ``train``, ``enjoy``, ``plot_train``, ``plot_from_file``, ``all_plots``
(those of ``python -m rl_zoo3.cli``) and ``record_video``. Environment ids ``"MinAtar/..."``
are registered first (if ``minatar`` is installed). ``import hlgauss_torch`` does not import
this module or rl_zoo3.

Examples:
    >>> from hlgauss_torch import zoo
    >>> sorted(zoo.ZOO_ALGOS)
    ['hlgauss_dqn', 'hlgauss_ppo', 'hlgauss_sac']
    >>> zoo.hyperparams_path("hlgauss_dqn").name
    'hlgauss_dqn.yml'
"""

from __future__ import annotations

import importlib
import runpy
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["COMMANDS", "ZOO_ALGOS", "hyperparams_path", "main", "register", "usage"]

#: rl-zoo3 name -> (class name in hlgauss_torch.sb3, rl-zoo3 algorithm whose search it reuses)
ZOO_ALGOS: dict[str, tuple[str, str]] = {
    "hlgauss_dqn": ("HLGaussDQN", "dqn"),
    "hlgauss_ppo": ("HLGaussPPO", "ppo"),
    "hlgauss_sac": ("HLGaussSAC", "sac"),
}
#: the launcher's commands (rl-zoo3's) and what each does
COMMANDS: dict[str, str] = {
    "train": "train an agent (with -optimize: tune its hyper-parameters)",
    "enjoy": "run a trained agent (-f logs/)",
    "record_video": "record a video of a trained agent (-f logs/)",
    "plot_train": "plot training curves from the monitor files (-f logs/)",
    "plot_from_file": "plot the results saved by all_plots",
    "all_plots": "compare the evaluations of several runs",
}
_OFF_POLICY = ("hlgauss_dqn", "hlgauss_sac")
_PLAY_COMMANDS = ("enjoy", "record_video")
_HYPERPARAMS_DIR = Path(__file__).resolve().parent / "zoo_hyperparams"


def hyperparams_path(algo: str) -> Path:
    """The hyper-parameter file shipped for ``algo`` (e.g. ``"hlgauss_dqn"``)."""
    if algo not in ZOO_ALGOS:
        raise ValueError(f"algo must be one of {sorted(ZOO_ALGOS)}, got {algo!r}")
    return _HYPERPARAMS_DIR / f"{algo}.yml"


class _PlayLoader:
    """What rl-zoo3's ``enjoy``/``record_video`` find in ``ALGOS`` for an off-policy algorithm.

    rl-zoo3 loads its own off-policy algorithms with a one-transition replay buffer (a
    hard-coded list of names in those scripts); this does the same for ours, so that
    watching an agent trained with a 1M buffer does not allocate one.
    """

    def __init__(self, algorithm: type[Any]) -> None:
        self.algorithm = algorithm
        self.__name__ = algorithm.__name__

    def load(self, path: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("buffer_size", 1)
        kwargs.setdefault("optimize_memory_usage", False)
        return self.algorithm.load(path, **kwargs)


def _import_rl_zoo3(module: str) -> Any:
    """Imports ``rl_zoo3.<module>``, or raises an ImportError that names what to install.

    rl-zoo3 imports more than it declares (``requests``, and ``seaborn`` for its plots): a
    missing module anywhere under it is reported with the extra that brings it.
    """
    try:
        return importlib.import_module(f"rl_zoo3.{module}")
    except ImportError as e:
        raise ImportError(
            f"hlgauss_torch.zoo could not import rl_zoo3.{module}: {e}. Install the extra "
            'with: pip install "hlgauss-torch[zoo]" (from a checkout: pip install -e ".[zoo]")'
        ) from e


def register(for_playing: bool = False) -> None:
    """Adds ``hlgauss_dqn``, ``hlgauss_ppo`` and ``hlgauss_sac`` to rl-zoo3's tables.

    Args:
        for_playing: Register the off-policy algorithms for ``enjoy``/``record_video`` (loaded
            with a one-transition replay buffer, as rl-zoo3 loads its own).

    Raises:
        ImportError: Without rl_zoo3 or a module it needs, naming the extra to install.
    """
    hyperparams_opt = _import_rl_zoo3("hyperparams_opt")
    utils = _import_rl_zoo3("utils")
    from . import sb3

    for name, (class_name, base) in ZOO_ALGOS.items():
        algorithm = getattr(sb3, class_name)
        playing = for_playing and name in _OFF_POLICY
        utils.ALGOS[name] = _PlayLoader(algorithm) if playing else algorithm
        hyperparams_opt.HYPERPARAMS_SAMPLER[name] = hyperparams_opt.HYPERPARAMS_SAMPLER[base]
        hyperparams_opt.HYPERPARAMS_CONVERTER[name] = hyperparams_opt.HYPERPARAMS_CONVERTER[base]


def _option(argv: Sequence[str], *names: str) -> str | None:
    """The value of the command-line option ``names`` (``--x v`` or ``--x=v``), if given."""
    for i, arg in enumerate(argv):
        for name in names:
            if arg == name and i + 1 < len(argv):
                return argv[i + 1]
            if arg.startswith(name + "="):
                return arg.split("=", 1)[1]
    return None


def usage() -> str:
    """The launcher's help text: its commands and an example of each."""
    lines = [
        "usage: python -m hlgauss_torch.zoo COMMAND [rl-zoo3 options]",
        "",
        "rl-zoo3's command line with hlgauss_dqn, hlgauss_ppo and hlgauss_sac registered.",
        "COMMAND --help lists the command's options (rl-zoo3's own).",
        "",
        "commands:",
    ]
    lines += [f"  {name:<15} {text}" for name, text in COMMANDS.items()]
    lines += [
        "",
        "examples:",
        "  python -m hlgauss_torch.zoo train --algo hlgauss_dqn --env CartPole-v1",
        "  python -m hlgauss_torch.zoo enjoy --algo hlgauss_dqn --env CartPole-v1 -f logs/",
        "",
        "train reads hlgauss_torch/zoo_hyperparams/<algo>.yml unless -conf/--conf-file is given.",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Runs rl-zoo3's command line (``argv`` without the program name) with our algorithms.

    Args:
        argv: ``COMMAND [options]``, as after ``python -m hlgauss_torch.zoo``; by default
            ``sys.argv[1:]``. ``--help`` (or nothing) prints :func:`usage`.

    Raises:
        SystemExit: For ``--help`` (status 0), no command or an unknown one (status 2), or a
            missing dependency (status 1, naming the extra to install).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        print(usage(), file=sys.stderr)
        raise SystemExit(2)
    if args[0] in ("-h", "--help"):
        print(usage())
        raise SystemExit(0)
    command = args[0]
    if command not in COMMANDS:
        print(usage(), file=sys.stderr)
        choices = ", ".join(COMMANDS)
        print(f"\nunknown command {command!r}: choose one of {choices}", file=sys.stderr)
        raise SystemExit(2)
    try:
        _run(command, args)
    except ImportError as e:
        if "hlgauss-torch[zoo]" not in str(e):
            raise
        raise SystemExit(str(e)) from None


def _run(command: str, args: list[str]) -> None:
    register(for_playing=command in _PLAY_COMMANDS)
    env = _option(args, "--env") or ""
    if env.startswith("MinAtar/"):
        from .sb3 import register_minatar_envs

        register_minatar_envs()
    algo = _option(args, "--algo")
    if command == "train" and algo in ZOO_ALGOS and _option(args, "-conf", "--conf-file") is None:
        args += ["--conf-file", str(hyperparams_path(algo))]
    if command == "record_video":
        _import_rl_zoo3("record_video")  # a missing dependency is reported before running it
        sys.argv = ["rl_zoo3.record_video", *args[1:]]
        runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)
        return
    cli = _import_rl_zoo3("cli")
    sys.argv = ["rl_zoo3", *args]
    cli.main()


if __name__ == "__main__":
    main()
