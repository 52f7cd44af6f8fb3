"""Methods copied from Stable-Baselines3 follow the installed SB3's originals.

Each method of ``hlgauss_torch.sb3`` that copies an SB3 method names, in its docstring, the
SB3 version and method it follows. This table holds a hash of each SB3 original as it was in
that version: when an SB3 upgrade changes one, the test says which copy to re-read.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import inspect
import re
import textwrap
from typing import Any

import pytest

pytest.importorskip("stable_baselines3")

import stable_baselines3

import hlgauss_torch.sb3 as sb3

#: The SB3 version the copies follow (the one their docstrings name).
FOLLOWED_VERSION = "2.9.2"

#: (our class, our method, SB3 class path, SB3 method, hash of the SB3 method's source)
FOLLOWED: list[tuple[str, str, str, str, str]] = [
    ("HLGaussDQN", "train", "stable_baselines3.dqn.dqn:DQN", "train", "4d5b4d130368ee1c"),
    ("HLGaussDQN", "_train_mse", "stable_baselines3.dqn.dqn:DQN", "train", "4d5b4d130368ee1c"),
    ("HLGaussDQN", "learn", "stable_baselines3.dqn.dqn:DQN", "learn", "ac511286314e7952"),
    ("HLGaussPPO", "train", "stable_baselines3.ppo.ppo:PPO", "train", "2b23409039ef2490"),
    ("HLGaussPPO", "learn", "stable_baselines3.ppo.ppo:PPO", "learn", "0c93f2611f8de800"),
    ("HLGaussSAC", "train", "stable_baselines3.sac.sac:SAC", "train", "f34954f7c4a6877b"),
    ("HLGaussSAC", "learn", "stable_baselines3.sac.sac:SAC", "learn", "796f572f9b433e16"),
    (
        "CategoricalQNetwork",
        "__init__",
        "stable_baselines3.dqn.policies:QNetwork",
        "__init__",
        "09aad9517030d01a",
    ),
    (
        "CategoricalQNetwork",
        "forward_logits",
        "stable_baselines3.dqn.policies:QNetwork",
        "forward",
        "c398a30ad085369c",
    ),
    (
        "CategoricalDQNPolicy",
        "make_q_net",
        "stable_baselines3.dqn.policies:DQNPolicy",
        "make_q_net",
        "11bd2cc8edaf7d6d",
    ),
    (
        "CategoricalActorCriticPolicy",
        "_build",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "_build",
        "1cfddbca4b7d2864",
    ),
    (
        "CategoricalActorCriticPolicy",
        "_latents",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "forward",
        "b2ffbd3f2a0ac4c6",
    ),
    (
        "CategoricalActorCriticPolicy",
        "forward",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "forward",
        "b2ffbd3f2a0ac4c6",
    ),
    (
        "CategoricalActorCriticPolicy",
        "evaluate_actions_with_logits",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "evaluate_actions",
        "e6a3313f615a4373",
    ),
    (
        "CategoricalActorCriticPolicy",
        "forward_value_logits",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "predict_values",
        "0be55cdc8f190e40",
    ),
    (
        "CategoricalContinuousCritic",
        "__init__",
        "stable_baselines3.common.policies:ContinuousCritic",
        "__init__",
        "cb70043a9a1e8083",
    ),
    (
        "CategoricalContinuousCritic",
        "forward_logits",
        "stable_baselines3.common.policies:ContinuousCritic",
        "forward",
        "3d55c404d9d68dbf",
    ),
    (
        "CategoricalContinuousCritic",
        "q1_forward",
        "stable_baselines3.common.policies:ContinuousCritic",
        "q1_forward",
        "82ae61edcb3b5027",
    ),
    (
        "CategoricalSACPolicy",
        "make_critic",
        "stable_baselines3.sac.policies:SACPolicy",
        "make_critic",
        "a91a69de046842a6",
    ),
]

_FOLLOWS = re.compile(r"Follows stable-baselines3 (\S+)'s ``(\w+)\.(\w+)``")


def _sb3_method(path: str, name: str) -> Any:
    module, cls = path.split(":")
    return getattr(getattr(importlib.import_module(module), cls), name)


def normalized_source(method: Any) -> str:
    """The method's source without its docstring, comments, blank lines or indentation."""
    lines = textwrap.dedent(inspect.getsource(method)).splitlines()
    node = ast.parse("\n".join(lines)).body[0]
    assert isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
    if ast.get_docstring(node) is not None:
        doc = node.body[0]
        assert doc.end_lineno is not None
        del lines[doc.lineno - 1 : doc.end_lineno]
    kept = (" ".join(line.split()) for line in lines)
    return "\n".join(line for line in kept if line and not line.startswith("#"))


def source_hash(method: Any) -> str:
    return hashlib.sha256(normalized_source(method).encode()).hexdigest()[:16]


@pytest.mark.parametrize(
    ("ours", "method", "path", "name", "expected"),
    FOLLOWED,
    ids=[f"{ours}.{method}" for ours, method, *_ in FOLLOWED],
)
def test_sb3_original_is_unchanged(
    ours: str, method: str, path: str, name: str, expected: str
) -> None:
    sb3_name = f"{path.split(':')[1]}.{name}"
    assert source_hash(_sb3_method(path, name)) == expected, (
        f"SB3's {sb3_name} changed since {FOLLOWED_VERSION} (installed: "
        f"{stable_baselines3.__version__}): re-read it and update {ours}.{method}, then the "
        f"hash in tests/sb3/test_sb3_upstream.py and the version its docstring names"
    )


@pytest.mark.parametrize(
    ("ours", "method", "path", "name"),
    [row[:4] for row in FOLLOWED],
    ids=[f"{ours}.{method}" for ours, method, *_ in FOLLOWED],
)
def test_copy_names_the_sb3_version_and_method_it_follows(
    ours: str, method: str, path: str, name: str
) -> None:
    doc = inspect.getdoc(getattr(getattr(sb3, ours), method)) or ""
    found = _FOLLOWS.findall(" ".join(doc.split()))
    assert found == [(FOLLOWED_VERSION, path.split(":")[1], name)], (
        f"{ours}.{method}'s docstring must say \"Follows stable-baselines3 "
        f"{FOLLOWED_VERSION}'s ``{path.split(':')[1]}.{name}``\", found {found}"
    )


def test_every_method_that_says_it_follows_sb3_is_checked() -> None:
    listed = {(ours, method) for ours, method, *_ in FOLLOWED}
    claimed = set()
    for name in sb3.__all__:
        obj = getattr(sb3, name)
        if not isinstance(obj, type):
            continue
        for attr, value in vars(obj).items():
            doc = getattr(value, "__doc__", None) or ""
            if _FOLLOWS.search(" ".join(doc.split())):
                claimed.add((name, attr))
    assert claimed == listed
