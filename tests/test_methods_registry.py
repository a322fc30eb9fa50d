"""The method registry: names, modes, make from gymnasium spaces, and its errors."""

import numpy as np
import pytest
from gymnasium.spaces import Box, Discrete

from fffb import Agent, FFFBAgent
from protocols import methods

OBS, ACT = Box(-np.inf, np.inf, (5,), np.float32), Box(-1.0, 1.0, (1,), np.float32)
SMALL = dict(hidden_sizes=(8,), esn_units=8, esn_layers=1)


def test_registered_names_and_modes():
    names = methods.names()
    for name in ["fffb", "fffb-no-reg", "fffb-sum", "fffb-full-graph", "fffb-mse-value"]:
        assert name in names
        assert methods.modes(name) == ("composed", "fb", "ff", "composed-held", "composed-mode")
        assert methods.describe(name)
    assert "beta_a=0.0" in methods.describe("fffb-no-reg")


@pytest.mark.parametrize(
    ("name", "field", "value"),
    [("fffb", "eta", 1e-4), ("fffb-no-reg", "beta_a", 0.0), ("fffb-sum", "composition", "sum"),
     ("fffb-full-graph", "eta", 1.0), ("fffb-mse-value", "value_loss", "mse")],
)  # fmt: skip
def test_make_applies_the_ablation(name, field, value):
    agent = methods.make(name, OBS, ACT, seed=0, **SMALL)
    assert isinstance(agent, Agent) and isinstance(agent, FFFBAgent)
    assert getattr(agent.cfg, field) == value
    a = agent.act(np.zeros(5, np.float32))
    assert ACT.contains(a)
    agent.observe(np.zeros(5), a, 1.0, np.ones(5), False, False)


def test_overrides_reach_the_config_and_override_the_ablation():
    agent = methods.make("fffb-no-reg", OBS, ACT, seed=3, beta_a=0.5, beta_T=2.0, **SMALL)
    assert agent.cfg.beta_a == 0.5 and agent.cfg.beta_T == 2.0


def test_unknown_method_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown method 'fffb-typo'.*'fffb-sum'"):
        methods.make("fffb-typo", OBS, ACT)
    with pytest.raises(ValueError, match="valid methods"):
        methods.modes("nope")


def test_unknown_field_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['betaT'\].*'beta_T'"):
        methods.make("fffb", OBS, ACT, betaT=3.0)
    with pytest.raises(ValueError, match="unknown config field"):
        methods.check_overrides("fffb-sum", {"nope": 1})
    with pytest.raises(ValueError, match="eta must be in"):
        methods.check_overrides("fffb", {"eta": 3.0})
    methods.check_overrides("fffb", {"eta": 0.5})


def test_non_box_spaces_are_refused():
    with pytest.raises(ValueError, match="Box action space"):
        methods.make("fffb", OBS, Discrete(3))


def test_register_refuses_duplicates_and_missing_composed():
    with pytest.raises(ValueError, match="already registered"):
        methods.register("fffb", lambda *a, **k: None, modes=("composed",), description="x")
    with pytest.raises(ValueError, match="must include 'composed'"):
        methods.register("other", lambda *a, **k: None, modes=("fb",), description="x")


def test_a_new_method_registers_through_the_same_call():
    name = "test-only-constant"

    class Constant(Agent):
        def __init__(self, obs_size, low, high, seed, **kw):
            self.low = low

        def reset(self, seed=None):
            pass

        def act(self, obs, mode="composed", deterministic=False):
            self.check_mode(mode)
            return self.low.copy()

        def observe(self, *args):
            return {}

        def state_dict(self):
            return {}

        def load_state_dict(self, state):
            pass

    methods.register(name, Constant, modes=("composed",), description="constant action")
    try:
        agent = methods.make(name, OBS, ACT)
        assert methods.modes(name) == ("composed",)
        with pytest.raises(ValueError, match="valid modes"):
            agent.act(np.zeros(5), mode="fb")
    finally:
        methods._REGISTRY.pop(name)
