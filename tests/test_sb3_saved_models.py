"""Models saved with the single-module layout load: their pickles name its module paths.

``tests/data/sb3_legacy/*.zip`` were saved by ``HLGaussDQN`` (``loss="hl_gauss"`` and
``loss="mse"``, whose scalar network was the categorical class with ``head_type="scalar"``),
``HLGaussPPO`` and ``HLGaussSAC`` when their policies lived in ``hlgauss_torch.sb3.policies``
and ``hlgauss_torch.sb3.sac``; ``expected.json`` holds their outputs on a few observations.
"""

from __future__ import annotations

import base64
import json
import zipfile
from pathlib import Path
from typing import Any

import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from hlgauss_torch.sb3 import (
    CategoricalActorCriticPolicy,
    CategoricalContinuousCritic,
    CategoricalDQNPolicy,
    CategoricalQNetwork,
    CategoricalSACPolicy,
    HLGaussDQN,
    HLGaussPPO,
    HLGaussSAC,
    ScalarQNetwork,
)

DATA = Path(__file__).resolve().parent / "data" / "sb3_legacy"
EXPECTED: dict[str, Any] = json.loads((DATA / "expected.json").read_text())


def _pickled_policy_module(path: Path) -> str:
    """The module path the saved ``policy_class`` pickle imports the class from."""
    policy_class = json.loads(zipfile.ZipFile(path).read("data"))["policy_class"]
    module = str(policy_class["__module__"])
    assert module.encode() in base64.b64decode(policy_class[":serialized:"])
    return module


@pytest.mark.parametrize(
    ("name", "q_net_class"),
    [("dqn_hl_gauss", CategoricalQNetwork), ("dqn_mse", ScalarQNetwork)],
)
def test_a_saved_dqn_loads_with_its_q_values(name: str, q_net_class: type) -> None:
    path = DATA / f"{name}.zip"
    assert _pickled_policy_module(path) == "hlgauss_torch.sb3.policies"
    model = HLGaussDQN.load(path, device="cpu")
    assert type(model.policy) is CategoricalDQNPolicy
    assert type(model.q_net) is type(model.q_net_target) is q_net_class
    assert "head_type" not in model.policy_kwargs
    expected = EXPECTED[name]
    q_values = model.q_net(th.tensor(expected["obs"]))
    th.testing.assert_close(q_values, th.tensor(expected["q_values"]))


def test_a_saved_ppo_loads_with_its_values() -> None:
    path = DATA / "ppo.zip"
    assert _pickled_policy_module(path) == "hlgauss_torch.sb3.policies"
    model = HLGaussPPO.load(path, device="cpu")
    assert type(model.policy) is CategoricalActorCriticPolicy
    expected = EXPECTED["ppo"]
    values = model.policy.predict_values(th.tensor(expected["obs"]))
    th.testing.assert_close(values, th.tensor(expected["values"]))


def test_a_saved_sac_loads_with_its_q_values() -> None:
    path = DATA / "sac.zip"
    assert _pickled_policy_module(path) == "hlgauss_torch.sb3.sac"
    model = HLGaussSAC.load(path, device="cpu")
    assert type(model.policy) is CategoricalSACPolicy
    assert type(model.critic) is CategoricalContinuousCritic
    expected = EXPECTED["sac"]
    q_values = model.critic(th.tensor(expected["obs"]), th.tensor(expected["actions"]))
    for q, want in zip(q_values, expected["q_values"], strict=True):
        th.testing.assert_close(q, th.tensor(want))


def test_a_reloaded_legacy_model_saves_under_the_new_paths(tmp_path: Path) -> None:
    model = HLGaussDQN.load(DATA / "dqn_mse.zip", device="cpu")
    model.save(tmp_path / "again.zip")
    assert _pickled_policy_module(tmp_path / "again.zip") == "hlgauss_torch.sb3.dqn.policies"
    again = HLGaussDQN.load(tmp_path / "again.zip", device="cpu")
    assert type(again.q_net) is ScalarQNetwork
    assert again.policy_kwargs["loss"] == "mse"
