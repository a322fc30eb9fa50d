"""The variants of the cart-pole sensitivity study (``protocols/sensitivity-*.toml``).

Each is the method with one open choice read another way (``fffb/config.py`` documents every
field), registered as a method so that a protocol lists them beside ``fffb`` and the report
compares them as it compares ablations. The protocols import this module (``imports``); it is not
loaded otherwise, so ``fffb methods`` lists them only for a store or protocol that uses them.

The variants, and the lead of the fidelity study (``docs/fidelity.md``) each one tests:

- ``fffb-traces-off``: no eligibility traces (eq. 32 directly): is the traced update what drifts
  the acting head's entropy early?
- ``fffb-accumulating-trace``: lambda_max2 = 0, so the slow trace e2 equals the fast accumulating
  one (lambda 0.5): the replacing trace's biased scale scores removed, traces kept.
- ``fffb-fb-first``: w held at 1 for the first 10 episodes (``fb_first_episodes``): FB dominates
  first, as the paper's Fig. 5 has it.
- ``fffb-w-clip``: w kept in [0.05, 0.95] (``w_clip``): the regularizer never fades to 0.
- ``fffb-dof5``: Student-t dof fixed at 5 (not learned): heavy tails (dof -> 2) ruled out.
- ``fffb-soft-target``: the plain soft target update, tau 0.01 (``target_nu`` = inf): t-soft at
  tau 0.5 is close to no target network.
- ``fffb-target-tau-0.1``: the t-soft target update at tau 0.1 (nu as Table 1): the same lead with
  a target five times slower than the default's, where the plain soft update at 0.01 does not
  learn cart-pole in 300 episodes.
- ``fffb-target-tau-0.25``: the same at tau 0.25, a target twice as slow as the default's, where
  tau 0.1 reached the threshold in one run of ten.
- ``fffb-tau-0.1``: optimality temperature tau 0.1: the exponential of eq. 24 no longer inert
  (with (1 - gamma)-scaled rewards, tau 1 makes c(delta) ~ delta).
- ``fffb-traces-off-tau-0.1``: both (stage 2's combination of the two leads that stage 1 left
  standing: the trace and the temperature).
"""

from __future__ import annotations

import math

from protocols import methods

__all__ = ["VARIANTS"]

#: name -> (what it tests, the config fields it changes)
VARIANTS: dict[str, tuple[str, dict]] = {
    "fffb-traces-off": ("study: no eligibility traces", {"traces": False}),
    "fffb-accumulating-trace": (
        "study: slow trace = the accumulating one (lambda_max2 = 0)",
        {"lambda_max2": 0.0},
    ),
    "fffb-fb-first": ("study: w held at 1 for the first 10 episodes", {"fb_first_episodes": 10}),
    "fffb-w-clip": ("study: w kept in [0.05, 0.95]", {"w_clip": 0.05}),
    "fffb-dof5": ("study: Student-t dof fixed at 5", {"dof": 5.0}),
    "fffb-soft-target": (
        "study: plain soft target update, tau 0.01",
        {"target_tau": 0.01, "target_nu": math.inf},
    ),
    "fffb-target-tau-0.1": ("study: t-soft target update at tau 0.1", {"target_tau": 0.1}),
    "fffb-target-tau-0.25": ("study: t-soft target update at tau 0.25", {"target_tau": 0.25}),
    "fffb-tau-0.1": ("study: optimality temperature tau = 0.1", {"tau": 0.1}),
    "fffb-traces-off-tau-0.1": (
        "study: no eligibility traces and tau = 0.1",
        {"traces": False, "tau": 0.1},
    ),
}

for _name, (_description, _fields) in VARIANTS.items():
    if _name not in methods.names():
        methods.register_variant(_name, _description, **_fields)
