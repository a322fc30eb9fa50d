"""Delay: exact lags, random-delay invariants, errors."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks
from protocols.failures import Delay
from protocols.failures.testing import CounterEnv, rollout


@pytest.mark.parametrize("k", [1, 3, 7])
def test_fixed_delay_exact_lag_over_episode(k):
    trace = rollout(Delay(CounterEnv(length=50), steps=k), seed=0)
    t = np.arange(51)
    expected = np.maximum(t - k, 0)
    np.testing.assert_array_equal(trace.obs[:, 0], expected)
    np.testing.assert_array_equal(trace.obs, trace.true_obs[expected])
    assert [f["age"] for f in trace.failure] == list(t - expected)
    assert [f["active"] for f in trace.failure] == list(t - expected > 0)


def test_zero_delay_is_identity():
    trace = rollout(Delay(CounterEnv(length=20), steps=0), seed=0)
    np.testing.assert_array_equal(trace.obs, trace.true_obs)
    assert all(f == {"mode": "delay", "active": False, "age": 0} for f in trace.failure)


def test_reset_reading_delivered_until_delayed_reading_exists():
    env = Delay(CounterEnv(), steps=4)
    obs, info = env.reset(seed=1)
    assert obs[0] == 0 and info["failure"]["active"] is False
    delivered = [env.step(np.zeros(1))[0][0] for _ in range(6)]
    assert delivered == [0, 0, 0, 0, 1, 2]


def test_delay_is_cleared_at_reset():
    env = Delay(CounterEnv(length=10), steps=3)
    rollout(env, seed=0)
    trace = rollout(env, seed=None, steps=4)
    np.testing.assert_array_equal(trace.obs[:, 0], [0, 0, 0, 0, 1])


@settings(max_examples=50, deadline=None)
@given(
    k_min=st.integers(0, 5),
    extra=st.integers(0, 5),
    seed=st.integers(0, 2**31),
    length=st.integers(1, 60),
)
def test_random_delay_invariants(k_min, extra, seed, length):
    k_max = k_min + extra
    trace = rollout(Delay(CounterEnv(length=length), steps=(k_min, k_max)), seed=seed)
    t = np.arange(len(trace.obs))
    step = trace.obs[:, 0].astype(int)
    # a delivered reading is a true reading of an earlier or the current step
    np.testing.assert_array_equal(trace.obs, trace.true_obs[step])
    assert np.all(np.diff(step) >= 0), "a reading replaced a newer one"
    lag = t - step
    assert np.all(lag <= k_max)
    assert np.all(lag >= np.minimum(t, k_min)), "a reading arrived before its delay"
    assert [f["age"] for f in trace.failure] == list(lag)
    assert [f["active"] for f in trace.failure] == list(lag > 0)


def test_random_delay_uses_the_whole_range():
    trace = rollout(Delay(CounterEnv(length=2000), steps=(1, 5)), seed=3)
    lags = np.arange(len(trace.obs)) - trace.obs[:, 0].astype(int)
    assert set(lags[5:]) == {1, 2, 3, 4, 5}


def test_degenerate_range_is_fixed_delay():
    a = rollout(Delay(CounterEnv(length=30), steps=(2, 2)), seed=0)
    b = rollout(Delay(CounterEnv(length=30), steps=2), seed=0)
    np.testing.assert_array_equal(a.obs, b.obs)


@pytest.mark.filterwarnings("ignore:.*infinity")
@pytest.mark.parametrize("steps", [3, (1, 5)])
def test_check_env_cartpole(steps):
    env = Delay(tasks.make("cartpole-bullet"), steps=steps)
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize(
    ("steps", "error", "match"),
    [
        (-1, ValueError, r"integer >= 0, got -1"),
        ((3, 1), ValueError, r"0 <= k_min <= k_max, got \(3, 1\)"),
        ((-1, 2), ValueError, r"0 <= k_min <= k_max, got \(-1, 2\)"),
        (1.5, TypeError, r"integer >= 0 or a pair .* got 1.5"),
        (True, TypeError, r"got True"),
        ((1, 2, 3), TypeError, r"got \(1, 2, 3\)"),
    ],
)
def test_bad_steps_are_errors(steps, error, match):
    with pytest.raises(error, match=match):
        Delay(CounterEnv(), steps=steps)


@pytest.mark.parametrize("k", [1, 3])
def test_per_dimension_delay_lags_only_its_dims(k):
    """dims=["b"]: b lags exactly k steps, a and c are delivered as measured; the age is the
    delayed dimension's."""
    trace = rollout(Delay(CounterEnv(length=30), steps=k, dims=["b"]), seed=0)
    t = np.arange(31)
    lagged = np.maximum(t - k, 0)
    np.testing.assert_array_equal(trace.obs[:, [0, 2]], trace.true_obs[:, [0, 2]])
    np.testing.assert_array_equal(trace.obs[:, 1], trace.true_obs[lagged, 1])
    assert [f["age"] for f in trace.failure] == list(t - lagged)


def test_two_latencies_stack_and_label_errors_name_the_valid_labels():
    env = Delay(Delay(CounterEnv(length=20), steps=3, dims=["c"]), steps=1, dims=["a"])
    trace = rollout(env, seed=0)
    t = np.arange(21)
    np.testing.assert_array_equal(trace.obs[:, 0], trace.true_obs[np.maximum(t - 1, 0), 0])
    np.testing.assert_array_equal(trace.obs[:, 1], trace.true_obs[:, 1])
    np.testing.assert_array_equal(trace.obs[:, 2], trace.true_obs[np.maximum(t - 3, 0), 2])
    with pytest.raises(ValueError, match=r"'a', 'b', 'c'|a, b, c"):
        Delay(CounterEnv(), steps=1, dims=["z"])


def test_per_dimension_delay_from_a_spec():
    from protocols import failures

    env = failures.make(tasks.make("cartpole-bullet"), {"mode": "delay", "steps": 2, "dims": ["x"]},
                        task="cartpole-bullet")  # fmt: skip
    obs0, _ = env.reset(seed=0)
    obs1 = env.step(np.zeros(1, dtype=np.float32))[0]
    x = tasks.get("cartpole-bullet").obs_labels.index("x")
    assert obs1[x] == obs0[x] and not np.array_equal(np.delete(obs1, x), np.delete(obs0, x))
