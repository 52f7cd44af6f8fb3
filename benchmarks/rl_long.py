"""The long run: the shipped MinAtar recipes of MSE, HL-Gauss and C51.

Each loss trains with ``minatar_dqn_kwargs(loss)``, the recipe the library recommends for it
(the schedule every loss shares plus that loss's own tuned settings, found by the same sweep
for every loss in ``rl_diagnose.py``), on Breakout, Asterix, Freeway and SpaceInvaders,
5 seeds (seed-major, so 3 a game finish first), 250k environment steps (``--steps``,
``--seeds``). Reported like ``rl_diagnose.py``: per game, and each loss against MSE averaged
over games with 95 % stratified bootstrap CIs. Cost: a 50k-step run takes 65-80 s with two
running side by side on this machine's two cores, so about 6-7 minutes a 250k run and
4 worker-hours for 3 seeds (36 runs), 6-7 for 5: the largest budget of about 6 worker-hours.
Two leads the long run raised are variants against their loss's recipe (``VARIANTS``), and
so is a learning-rate check at this budget, each loss at 1e-3 and at 3e-3.

Run: ``python -m benchmarks.rl_long [--quick] [--workers 2]``; resumable
(``results/rl_long/raw``), so it can be spread over sessions.
"""

from __future__ import annotations

from typing import Any

from benchmarks.rl_diagnose import sweep
from hlgauss_torch.sb3 import minatar_dqn_kwargs

GAMES = (
    "MinAtar/Breakout-v1",
    "MinAtar/Asterix-v1",
    "MinAtar/Freeway-v1",
    "MinAtar/SpaceInvaders-v1",
)
LOSSES = ("mse", "hl_gauss", "c51")
STEPS = 250_000
#: environments stepped together, with the updates per transition kept (rl_diagnose's
#: ``n_envs``). One: rl_diagnose's ``*_vec4`` variants (4 environments, 50k steps, 3 seeds a
#: game) were no faster on this machine (median 80 s a run against 65-80 s for one
#: environment), and their intervals were too wide to call the curves the same (MSE's last
#: window -14 % [-27 %, +2 %]), so the long run steps one environment, as the diagnosis did.
N_ENVS = 1


def tuned_overrides(loss: str) -> dict[str, Any]:
    """What ``minatar_dqn_kwargs(loss)`` sets beyond the schedule every loss shares."""
    tuned, shared = minatar_dqn_kwargs(loss), minatar_dqn_kwargs(loss, tuned=False)
    return {k: v for k, v in tuned.items() if shared.get(k) != v}


VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    loss: (
        loss,
        "shipped recipe",
        tuned_overrides(loss) | ({"n_envs": N_ENVS} if N_ENVS > 1 else {}),
    )
    for loss in LOSSES
}
#: two leads the 3-seed long run raised, each one factor against its loss's shipped recipe:
#: C51's learning rate (its 3e-3 was chosen on two games at 50k steps) and a support that
#: covers the long run's TD targets, which left ``[-10, 10]`` from about 70k steps. The wider
#: support keeps the bin width (30 / 76 bins, about 0.4, as 20 / 51), so ``sigma_ratio``
#: and the head's resolution stay the same and only the range changes.
WIDE_SUPPORT = {"v_max": 20.0, "num_bins": 76}
WIDE = "support [-10, 20]"
VARIANTS |= {
    "c51_lr1e-3": ("c51", "learning rate", tuned_overrides("c51") | {"learning_rate": 1e-3}),
    "hl_gauss_vmax20": ("hl_gauss", WIDE, tuned_overrides("hl_gauss") | WIDE_SUPPORT),
    "c51_vmax20": ("c51", WIDE, tuned_overrides("c51") | WIDE_SUPPORT),
}
#: the same learning-rate check for every loss at this budget, before any recipe changes on
#: it: each loss at both 1e-3 and 3e-3 (its recipe is one of the two; C51's other is the lead
#: above), so that no loss gets more tuning at 250k steps than another
LR_CHECK = {1e-3: "lr1e-3", 3e-3: "lr3e-3"}
VARIANTS |= {
    f"{loss}_{tag}": (loss, "learning rate", tuned_overrides(loss) | {"learning_rate": lr})
    for loss in LOSSES
    for lr, tag in LR_CHECK.items()
    if minatar_dqn_kwargs(loss)["learning_rate"] != lr and f"{loss}_{tag}" not in VARIANTS
}
#: the lower side of the bracket for the two losses the long-run rule compares (the rule in
#: ``benchmarks/README.md``): 1e-3 won at both, so each needs a tried rate below it
VARIANTS |= {
    f"{loss}_lr3e-4": (loss, "learning rate", tuned_overrides(loss) | {"learning_rate": 3e-4})
    for loss in ("mse", "hl_gauss")
}
#: HL-Gauss at its best 250k-step rate on the support the long runs' targets needed
VARIANTS["hl_gauss_lr1e-3_vmax20"] = (
    "hl_gauss",
    f"learning rate 1e-3 + {WIDE}",
    tuned_overrides("hl_gauss") | {"learning_rate": 1e-3} | WIDE_SUPPORT,
)
BASELINE = {loss: loss for loss in LOSSES}
#: the leads against MSE's recipe too, since no MSE variant changes the same setting, and
#: each cross-entropy against MSE at the same learning rate
EXTRA_PAIRS = (
    *((v, "mse") for v in ("c51_lr1e-3", "hl_gauss_vmax20", "c51_vmax20")),
    ("hl_gauss_lr1e-3", "mse"),
    ("hl_gauss", "mse_lr3e-3"),
    ("c51", "mse_lr3e-3"),
)


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.rl_long``."""
    sweep(
        "rl_long",
        VARIANTS,
        BASELINE,
        GAMES,
        f"The long run: shipped MinAtar recipes, {STEPS // 1000}k steps",
        argv,
        steps=STEPS,
        seeds=5,
        quick_variants=("mse", "hl_gauss"),
        doc=__doc__,
        aggregate=True,
        extra_pairs=EXTRA_PAIRS,
    )


if __name__ == "__main__":
    main()
