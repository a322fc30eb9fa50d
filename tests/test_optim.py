"""FlatTDAmsProp == tmomentum's TLaProp (td-AmsProp), and the flat parameter views."""

import math

import pytest
import torch
from tmomentum.optimizers import TLaProp

from fffb.optim import FlatParams, FlatTDAmsProp

SHAPES = [(7, 3), (3,), (1,), (20, 5), (5,)]


def _params(seed):
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(s, generator=g)) for s in SHAPES]


@pytest.mark.parametrize("amsgrad", [0.99999, 0.9, 0.0])
@pytest.mark.parametrize("k_dof", [1.0, math.inf])
def test_fast_optimizer_matches_tlaprop_over_50_steps(amsgrad, k_dof):
    ref, fast = _params(0), _params(0)
    kwargs = dict(lr=3e-3, k_dof=k_dof, betas=(0.9, 0.999), eps=1e-8, amsgrad=amsgrad)
    ref_opt = TLaProp(ref, **kwargs)
    flat = FlatParams(fast)
    fast_opt = FlatTDAmsProp(flat, **kwargs)
    g = torch.Generator().manual_seed(1)
    for step in range(50):
        scale = 100.0 if step == 20 else 1.0  # one outlier gradient exercises t-momentum
        grads = [torch.randn(s, generator=g) * scale for s in SHAPES]
        for p, gr in zip(ref, grads, strict=True):
            p.grad = gr.clone()
        for p, gr in zip(fast, grads, strict=True):
            p.grad.copy_(gr)  # the flat gradient buffer, through the parameter's view
        ref_opt.step()
        fast_opt.step()
    for p, q in zip(ref, fast, strict=True):
        assert torch.allclose(p, q, atol=1e-6, rtol=0), (p - q).abs().max()
    moved = sum((p - q).abs().sum() for p, q in zip(ref, _params(0), strict=True))
    assert moved > 0.1  # the comparison is not vacuous


def test_flat_params_are_views():
    params = _params(2)
    values = [p.detach().clone() for p in params]
    flat = FlatParams(params)
    for p, v in zip(params, values, strict=True):
        assert torch.equal(p.detach(), v)
    flat.flat.add_(1.0)
    assert torch.equal(params[0].detach(), values[0] + 1.0)
    (params[1].sum() * 2.0).backward()
    assert torch.equal(flat.segments(flat.grad)[1], torch.full((3,), 2.0))
    flat.check_views()
    params[0].grad = None
    with pytest.raises(RuntimeError, match="no longer views"):
        flat.check_views()


def test_bad_arguments():
    with pytest.raises(ValueError, match="amsgrad must be in"):
        FlatTDAmsProp(FlatParams(_params(0)), amsgrad=1.5)


@pytest.mark.parametrize("amsgrad", [0.0, 0.99999])
def test_fused_batched_step_matches_the_eager_one(amsgrad):
    """fffb.fused.td_amsprop (one compiled kernel) is BatchedTDAmsProp's eager step to float32
    rounding, per seed and per tensor, also after the batch shrinks (no recompile per size)."""
    pytest.importorskip("torch._inductor")
    from fffb.optim import BatchedTDAmsProp, SegmentLayout

    layout = SegmentLayout([50, 7, 300, 1])
    gen = torch.Generator().manual_seed(0)
    init = torch.randn(4, layout.numel, generator=gen)
    grads = [torch.randn(4, layout.numel, generator=gen) * (1 + k) for k in range(6)]
    out = []
    for fused in (False, True):
        param, grad = init.clone(), torch.zeros_like(init)
        opt = BatchedTDAmsProp(param, grad, layout, lr=1e-2, amsgrad=amsgrad, fused=fused)
        for g in grads:
            grad.copy_(g)
            opt.step()
        out.append((param.clone(), opt.w_t.clone(), opt.exp_avg.clone()))
    for eager, fused_ in zip(*out, strict=True):
        assert torch.allclose(eager, fused_, rtol=1e-5, atol=1e-6)
    assert not torch.equal(out[0][0], init)
    # a shrunk batch (3 of the 4 seeds) runs through the same compiled kernel and still agrees
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    for fused in (False, True):
        param, grad = init[:3].clone(), grads[0][:3].clone()
        opt = BatchedTDAmsProp(param, grad, layout, lr=1e-2, amsgrad=amsgrad, fused=fused)
        opt.step()
        out.append(param)
    assert torch.allclose(out[-2], out[-1], rtol=1e-5, atol=1e-6)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs  # no recompile
