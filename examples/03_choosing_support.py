# %% [markdown]
# # Choosing a support and sigma
#
# HL-Gauss has three hyper-parameters beyond the network: the range `[min_value, max_value]`,
# the number of bins, and `sigma` (by default 0.75 bin widths). This notebook shows what each
# does to the target distribution and to the value read back from it: the bias near the ends
# and its remedy, what happens to targets outside the support, and transforms for returns
# that span orders of magnitude.

# %%
import matplotlib.pyplot as plt
import torch

from hlgauss_torch import (
    HLGaussLoss,
    SymlogTransform,
    TwoHotLoss,
    h_inverse,
    h_transform,
    padded_range,
    return_range,
    symexp,
    symlog,
    transformed_edges,
)

# %% [markdown]
# ## Sigma: how many bins share the mass
# The paper recommends thinking of `sigma / bin_width`; at 0.75 about 6 bins get mass.

# %%
y = torch.tensor([0.3])
fig, axes = plt.subplots(1, 4, figsize=(12, 2.5), sharey=True)
for ax, ratio in zip(axes, (0.25, 0.75, 1.5, 3.0)):
    loss = HLGaussLoss(-5.0, 5.0, 21, sigma_ratio=ratio)
    ax.bar(loss.centers.numpy(), loss.transform_to_probs(y)[0].numpy(), width=0.45)
    ax.set_title(f"sigma = {ratio} bins")
plt.show()

# %% [markdown]
# Small ratios make the readout `sum p_i c_i` oscillate with the target inside each bin
# (the histogram is nearly one-hot); from about 0.5 bins on, this vanishes.

# %%
ys = torch.linspace(-2.0, 2.0, 2001)
for ratio in (0.25, 0.5, 0.75):
    loss = HLGaussLoss(-5.0, 5.0, 21, sigma_ratio=ratio)
    err = loss.transform_from_probs(loss.transform_to_probs(ys)) - ys
    plt.plot(
        ys.numpy(), err.numpy(), label=f"sigma = {ratio} bins (max |err| {err.abs().max():.1e})"
    )
plt.xlabel("target")
plt.ylabel("readout error")
plt.legend()
plt.show()

# %% [markdown]
# ## The ends of the support: bias and its remedy
# Near the ends part of the Gaussian falls outside and is folded back in, so the readout is
# pulled inwards, by up to about 0.7 bins. Two-Hot is exact up to the ends. `padded_range`
# widens the support so that every value of interest is 5 sigma inside it.

# %%
lo, hi = 0.0, 100.0
plain = HLGaussLoss(lo, hi, 51)
padded = HLGaussLoss(*padded_range(lo, hi, 51), 51)
two_hot = TwoHotLoss(lo, hi, 51)
ys = torch.linspace(lo, hi, 1001)
for loss, label in (
    (plain, "HL-Gauss on [0, 100]"),
    (padded, "HL-Gauss, padded_range"),
    (two_hot, "Two-Hot on [0, 100]"),
):
    err = loss.transform_from_probs(loss.transform_to_probs(ys)) - ys
    plt.plot(ys.numpy(), err.numpy(), label=f"{label} (max |err| {err.abs().max():.2g})")
plt.xlabel("target")
plt.ylabel("readout - target")
plt.legend()
plt.show()
print("padded support:", padded_range(lo, hi, 51))

# %% [markdown]
# ## Targets outside the support
# `out_of_range="clip"` (default) treats them as the nearest end; `"truncate"` is the paper's
# listing (the Gaussian at the true target, renormalised over the support), computed in log
# space: the paper's code returns NaN here from about 6 sigma out.

# %%
targets = torch.tensor([100.0, 101.0, 103.0, 110.0, 1e6, float("inf")])
for policy in ("clip", "truncate"):
    loss = HLGaussLoss(lo, hi, 51, out_of_range=policy)
    p = loss.transform_to_probs(targets)
    print(policy, "sums:", p.sum(-1).tolist())
    print("   mass on the last bin:", [round(v, 4) for v in p[:, -1].tolist()])

# %% [markdown]
# To choose the range for returns, bound them from the rewards and discount:

# %%
print("CartPole (+1 per step, gamma 0.99):", return_range(0.0, 1.0, 0.99))
print("rewards in [-1, 1], gamma 0.997:", return_range(-1.0, 1.0, 0.997))

# %% [markdown]
# ## Large returns: transforms
# Either squash the targets (`symlog`, or `h` of Pohlen et al. 2018 as in MuZero) and keep a
# uniform support (usually the better choice: sigma stays a fixed number of bins), or keep the
# targets and space the bins with `transformed_edges`; then `sigma` is in value units, so it
# smooths over several of the narrow bins near 0 and almost none of the wide ones far out.

# %%
x = torch.linspace(-1000.0, 1000.0, 2001)
plt.plot(x.numpy(), symlog(x).numpy(), label="symlog")
plt.plot(x.numpy(), h_transform(x).numpy(), label="h (eps = 1e-3)")
plt.legend()
plt.xlabel("x")
plt.show()
small = torch.tensor([1e-6, 1e-3, 1.0, 1e3, 1e6])
print("h^-1(h(x)) / x - 1:", (h_inverse(h_transform(small)) / small - 1).tolist())
print("symexp(symlog(x)) / x - 1:", (symexp(symlog(small)) / small - 1).tolist())

edges = transformed_edges(-1000.0, 1000.0, 51, SymlogTransform())
print("symlog-spaced edges near 0:", [round(v, 3) for v in edges[24:28].tolist()])
print("... and at the ends:", [round(v, 1) for v in edges[:3].tolist()])
loss = HLGaussLoss(edges=edges, sigma=0.5)
print(loss)

# the same range the usual way: HL-Gauss on symlog(targets), uniform bins in symlog space
loss = HLGaussLoss(float(symlog(torch.tensor(-1000.0))), float(symlog(torch.tensor(1000.0))), 51)
targets = torch.tensor([-500.0, 0.1, 3.0, 700.0])
print("round trip:", symexp(loss.transform_from_probs(loss.transform_to_probs(symlog(targets)))))
