# %% [markdown]
# # Replace `nn.MSELoss` with HL-Gauss in a supervised regression
#
# The scikit-learn **diabetes** data set (442 patients, 10 features, a disease-progression
# score between 25 and 346; bundled with scikit-learn, nothing to download). We train the same
# small MLP three ways and compare held-out error:
#
# * **MSE**: a scalar output and `F.mse_loss`;
# * **HL-Gauss**: 51 logits and `HLGaussLoss` (sigma = 0.75 bin widths, paper §3.1);
# * **Two-Hot**: 51 logits and `TwoHotLoss`.
#
# The only changes from the MSE model are the last layer and the loss. `HLGAUSS_QUICK=1`
# shrinks the run to a few seconds.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from sklearn.datasets import load_diabetes
from sklearn.model_selection import train_test_split
from sklearn.preprocessing import StandardScaler
from torch import nn

from hlgauss_torch import CategoricalHead, HLGaussLoss, TwoHotLoss

QUICK = os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")
EPOCHS = 30 if QUICK else 400
SEEDS = [0] if QUICK else [0, 1, 2, 3, 4]
torch.set_num_threads(1)

x, y = load_diabetes(return_X_y=True)
x_tr, x_te, y_tr, y_te = train_test_split(x, y, test_size=0.25, random_state=0)
scaler = StandardScaler().fit(x_tr)
x_tr, x_te = (torch.tensor(scaler.transform(a), dtype=torch.float32) for a in (x_tr, x_te))
y_tr, y_te = (torch.tensor(a, dtype=torch.float32) for a in (y_tr, y_te))
print(x_tr.shape, x_te.shape, f"targets in [{y.min():.0f}, {y.max():.0f}]")

# %% [markdown]
# The support must cover the targets: [0, 400] with 51 bins (about 7.8 units per bin).

# %%
hl_gauss = HLGaussLoss(min_value=0.0, max_value=400.0, num_bins=51)
two_hot = TwoHotLoss(min_value=0.0, max_value=400.0, num_bins=51)


def body() -> nn.Module:
    return nn.Sequential(nn.Linear(10, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())


def make_model(kind: str) -> nn.Module:
    if kind == "mse":
        return nn.Sequential(body(), nn.Linear(64, 1), nn.Flatten(0))
    loss = hl_gauss if kind == "hl_gauss" else two_hot
    return nn.Sequential(body(), CategoricalHead.for_loss(64, loss))


def predict(kind: str, model: nn.Module, inputs: torch.Tensor) -> torch.Tensor:
    out = model(inputs)
    if kind == "mse":
        return out
    return (hl_gauss if kind == "hl_gauss" else two_hot).value_from_logits(out)


def train(kind: str, seed: int) -> tuple[nn.Module, float]:
    torch.manual_seed(seed)
    model = make_model(kind)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(EPOCHS):
        perm = torch.randperm(len(x_tr))
        for idx in perm.split(32):
            out = model(x_tr[idx])
            if kind == "mse":
                loss = F.mse_loss(out, y_tr[idx])
            elif kind == "hl_gauss":
                loss = hl_gauss(out, y_tr[idx])
            else:
                loss = two_hot(out, y_tr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        rmse = torch.sqrt(F.mse_loss(predict(kind, model, x_te), y_te)).item()
    return model, rmse


results: dict[str, list[float]] = {}
models: dict[str, nn.Module] = {}
for kind in ("mse", "hl_gauss", "two_hot"):
    for seed in SEEDS:
        model, rmse = train(kind, seed)
        results.setdefault(kind, []).append(rmse)
        models.setdefault(kind, model)
    print(
        f"{kind:9s} held-out RMSE {np.mean(results[kind]):6.2f} ± {np.std(results[kind]):.2f}"
        f" over {len(SEEDS)} seed(s)"
    )

# %% [markdown]
# On this small, noisy data set the three losses end up close; the paper's gains come from
# deep RL, where targets are bootstrapped, noisy and non-stationary. What the categorical head
# adds for free is a **predictive distribution**: below, for a few held-out patients.

# %%
with torch.no_grad():
    probs = torch.softmax(models["hl_gauss"](x_te[:4]), -1)
fig, axes = plt.subplots(1, 4, figsize=(12, 2.6), sharey=True)
for i, ax in enumerate(axes):
    ax.bar(hl_gauss.centers.numpy(), probs[i].numpy(), width=7.0)
    ax.axvline(y_te[i].item(), color="k", ls="--", label="true")
    ax.axvline(hl_gauss.transform_from_probs(probs[i]).item(), color="tab:red", label="mean")
    ax.set_title(f"patient {i}")
    ax.set_xlabel("progression score")
axes[0].set_ylabel("predicted probability")
axes[0].legend(fontsize=8)
fig.tight_layout()
plt.show()
