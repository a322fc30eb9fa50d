"""Batch invariance: a seed's numbers do not depend on how many seeds share its tensors.

Op level (fffb.invariant and the ATen kernels the batched method relies on): the rows of an
N-row input give bit for bit what each row gives alone, forward and backward, for wide-ranged
inputs. Trajectory level: a seed stepped alone, beside two other seeds and beside four others
(with the machine's native SIMD kernels, eager and fused) takes the same actions and reports the
same metrics at every step.
"""

import numpy as np
import pytest
import torch
from torch.nn import functional as F

import tasks
from fffb import invariant
from fffb.optim import SegmentLayout
from protocols import methods


def _wide(n: int, size: int = 100) -> torch.Tensor:
    return torch.randn(n, 1, size, generator=torch.Generator().manual_seed(n)) * 6.0


OPS = {
    "invariant.log1p": lambda t: invariant.log1p(t.abs()),
    "invariant.log1p(-w)": lambda t: invariant.log1p(-0.999 * invariant.sigmoid(t)),
    "invariant.softplus": invariant.softplus,
    "invariant.sigmoid": invariant.sigmoid,
    "invariant.silu": invariant.silu,
    "exp": torch.exp,
    "expm1": lambda t: torch.expm1(t.clamp(max=20.0)),
    "tanh": torch.tanh,
    "log": lambda t: torch.log(t.abs() + 1e-3),
    "lgamma": lambda t: torch.lgamma(t.abs() + 0.1),
    "digamma": lambda t: torch.digamma(t.abs() + 0.1),
    "sqrt": lambda t: torch.sqrt(t.abs() + 1e-3),
    "rsqrt": lambda t: torch.rsqrt(t.abs() + 1e-3),
    "layer_norm": lambda t: F.layer_norm(t, (t.shape[-1],)) * torch.arange(t.shape[-1]),
    "lerp": lambda t: torch.lerp(t, torch.tanh(t), 0.3),
    "logsumexp": lambda t: torch.logsumexp(torch.stack([t, 0.5 * t]), 0),
    "vector_norm": lambda t: torch.linalg.vector_norm(t, dim=-1),
}


@pytest.mark.parametrize("name", list(OPS))
@pytest.mark.parametrize("n", [3, 17])
def test_each_row_rounds_as_it_does_alone(name, n):
    fn = OPS[name]
    for trial in range(20):
        x = (_wide(n) + trial).requires_grad_()
        y = fn(x)
        (g,) = torch.autograd.grad(y.sum(), x)
        for i in (0, n // 2, n - 1):
            xi = x[i : i + 1].detach().clone().requires_grad_()
            yi = fn(xi)
            (gi,) = torch.autograd.grad(yi.sum(), xi)
            assert torch.equal(y[i : i + 1], yi), (name, trial, i)
            assert torch.equal(g[i : i + 1], gi), (name, trial, i)


def test_invariant_functions_are_the_functions():
    x = torch.linspace(-30.0, 30.0, 2001, dtype=torch.float64)
    assert torch.allclose(invariant.softplus(x), F.softplus(x), rtol=1e-12, atol=0)
    assert torch.allclose(invariant.sigmoid(x), torch.sigmoid(x), rtol=1e-12, atol=1e-300)
    assert torch.allclose(invariant.silu(x), F.silu(x), rtol=1e-12, atol=1e-300)
    u = torch.cat([torch.logspace(-12, 6, 500, dtype=torch.float64), -torch.rand(100) * 0.99])
    assert torch.allclose(invariant.log1p(u), torch.log1p(u), rtol=1e-12, atol=0)
    xr = x.clone().requires_grad_()
    (g,) = torch.autograd.grad(invariant.softplus(xr).sum(), xr)
    assert torch.allclose(g, torch.sigmoid(x), rtol=1e-8, atol=1e-300)  # 1 above the threshold
    ur = u.clone().requires_grad_()
    (g,) = torch.autograd.grad(invariant.log1p(ur).sum(), ur)
    assert torch.allclose(g, 1.0 / (1.0 + u), rtol=1e-12, atol=0)


def test_segment_sums_of_one_row_equal_those_of_a_row_of_many():
    layout = SegmentLayout([239_000, 100, 1, 5_000])
    x = torch.randn(4, layout.numel, generator=torch.Generator().manual_seed(0))
    many_sum, many_norm = layout.segment_sum(x), layout.segment_norm_sq(x)
    for i in range(4):
        assert torch.equal(layout.segment_sum(x[i : i + 1]), many_sum[i : i + 1])
        assert torch.equal(layout.segment_norm_sq(x[i : i + 1].clone()), many_norm[i : i + 1])
    assert invariant.scalar_pow(0.999, torch.arange(40))[7].item() == 0.999**7.0


def _trajectory(method: str, seeds: list[int], target: int, steps: int, fused: bool):
    """Seed ``target``'s actions and metrics over ``steps`` online steps of a group ``seeds``
    on cart-pole (each seed on its own env; an episode that ends resets that seed alone)."""
    envs = [tasks.make("cartpole-bullet") for _ in seeds]
    core = methods.make_batched(method, envs[0].observation_space, envs[0].action_space, seeds,
                                fused=fused)  # fmt: skip
    obs = [env.reset(seed=s)[0] for s, env in zip(seeds, envs, strict=True)]
    pos, out = seeds.index(target), []
    for t in range(steps):
        stacked = np.stack(obs)
        actions = core.act(stacked)
        res = [env.step(actions[i]) for i, env in enumerate(envs)]
        m = core.observe(stacked, actions, np.array([r[1] for r in res]),
                         np.stack([r[0] for r in res]), np.array([r[2] for r in res]),
                         np.array([r[3] for r in res]))  # fmt: skip
        out.append(np.concatenate([actions[pos], [m[k][pos] for k in sorted(m)]]))
        for i, r in enumerate(res):
            if r[2] or r[3]:
                core.reset(i)
                obs[i] = envs[i].reset(seed=1000 * seeds[i] + t)[0]
            else:
                obs[i] = r[0]
    for env in envs:
        env.close()
    return np.stack(out)


@pytest.mark.parametrize(
    ("method", "fused", "steps"),
    [("fffb", False, 60), ("fffb-sum", False, 40), ("fffb", True, 40)],
)
def test_a_seed_alone_and_in_any_group_takes_the_same_steps(method, fused, steps):
    """Native kernels, no special mode: seed 0 alone, beside seeds 1 and 2, and fourth of five."""
    alone = _trajectory(method, [0], 0, steps, fused)
    for group in ([1, 0, 2], [5, 6, 7, 0, 9]):
        batched = _trajectory(method, group, 0, steps, fused)
        same = (alone == batched) | (np.isnan(alone) & np.isnan(batched))
        assert same.all(), (group, int(np.argwhere(~same.all(1))[0, 0]))


@pytest.mark.parametrize("b, zero_row", [(1, False), (2, True)])
def test_the_batched_linear_gives_autograds_gradients_bit_for_bit(b, zero_row):
    """fffb.networks.batched_linear forms the weight's gradient in the weight's layout (g^T x,
    not autograd's (x^T g)^T): the same values, bit for bit, where each entry is one product, as
    in every product of the method with mc_samples = 1 (one row, or a second row that carries no
    gradient). Two rows that both carry gradient (mc_samples >= 2) may round differently."""
    from fffb.networks import batched_linear

    gen = torch.Generator().manual_seed(0)
    for n, i, o in ((1, 100, 100), (3, 305, 100), (30, 100, 100), (4, 100, 15), (2, 7, 100)):
        x, w, bias = (torch.randn(shape, generator=gen).requires_grad_()
                      for shape in ((n, b, i), (n, o, i), (n, o)))  # fmt: skip
        g = torch.randn(n, b, o, generator=gen)
        if zero_row:
            g[:, 1] = 0.0  # a second row without gradient (the heads at s', detached)
        ref = torch.baddbmm(bias.unsqueeze(1), x, w.transpose(1, 2))
        want = torch.autograd.grad(ref, (x, w, bias), g)
        out = batched_linear(x, w, bias)
        got = torch.autograd.grad(out, (x, w, bias), g)
        assert torch.equal(out, ref)
        for a, e in zip(got, want, strict=True):
            assert torch.equal(a, e)
        assert got[1].is_contiguous()


@pytest.mark.parametrize("k", [1, 2])
def test_draws_transformed_for_all_seeds_equal_each_seeds_own_student_t(k):
    """The seed-batched method draws each seed's Student-t noise from its own generator and
    transforms all seeds' draws at once (fffb.method.draw_t, fffb.distributions.standard_t_from):
    values and gradient in df bit for bit those of each seed's fffb.distributions.standard_t."""
    from fffb import distributions as dist
    from fffb.method import draw_t

    n, size = 5, 6
    head = 2.0 + 5.0 * torch.rand(n, 1, 1, generator=torch.Generator().manual_seed(1))
    head.requires_grad_()
    d = dist.student_t(head, torch.randn(n, 1, size), torch.ones(n, 1, size))
    weight = torch.randn(n, k, size)

    gens = [torch.Generator().manual_seed(10 + i) for i in range(n)]
    alone = torch.stack([dist.standard_t(d.df[i], (k, 1, size), gens[i]).reshape(k, size)
                         for i in range(n)])  # fmt: skip
    (want,) = torch.autograd.grad((alone * weight).sum(), head)

    gens = [torch.Generator().manual_seed(10 + i) for i in range(n)]
    batched = dist.standard_t_from(d.df, *draw_t(d, k, gens, range(n)))
    (got,) = torch.autograd.grad((batched * weight).sum(), head)
    assert torch.equal(batched, alone)
    assert torch.equal(got, want)
    # a seed that draws nothing (it waits) gets y = 0
    gens = [torch.Generator().manual_seed(10 + i) for i in range(n)]
    some = dist.standard_t_from(d.df, *draw_t(d, k, gens, [0, 2]))
    assert torch.equal(some[[0, 2]], batched[[0, 2]]) and not some[[1, 3, 4]].any()
