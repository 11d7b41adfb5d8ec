"""The fused Rust CPU compositing kernel against the tch backend and plain PyTorch."""

from __future__ import annotations

import pytest
import torch

import pmrs
from test_composite import make_inputs, reference


@pytest.mark.parametrize("channels", [3, 256])
@pytest.mark.parametrize("with_t_bg", [False, True])
def test_fused_agrees_with_torch_float32(channels, with_t_bg):
    sigma, deltas, values, t = make_inputs(r=57, n=64, c=channels, dtype=torch.float32)
    bg = torch.rand(channels) if with_t_bg else None
    tt = t if with_t_bg else None
    leaves = {}

    def run(backend):
        s, d, v = (x.clone().requires_grad_() for x in (sigma, deltas, values))
        out = pmrs.composite(s, d, v, t=tt, background=bg, backend=backend)
        gen = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=gen)).sum() for o in out)
        loss.backward()
        leaves[backend] = (s.grad, d.grad, v.grad)
        return out

    fused, torch_out = run("fused"), run("torch")
    for a, b in zip(fused, torch_out):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    for a, b in zip(leaves["fused"], leaves["torch"]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_auto_picks_fused_for_cpu_float32():
    sigma, deltas, values, _ = make_inputs(dtype=torch.float32, requires_grad=True)
    out = pmrs.composite(sigma, deltas, values)
    assert type(out.values.grad_fn).__name__ == "_FusedCompositeBackward"
    out64 = pmrs.composite(*[x.double() for x in (sigma, deltas, values)])
    assert "Fused" not in type(out64.values.grad_fn).__name__
    # Features wider than measured go to libtorch when they need a gradient; without one,
    # to the fused kernel (its forward is the faster one, BENCHMARKS.md).
    wide = torch.randn(7, 11, pmrs.compositing.FUSED_MAX_AUTO_CHANNELS + 1, requires_grad=True)
    out_wide = pmrs.composite(sigma, deltas, wide)
    assert "Fused" not in type(out_wide.values.grad_fn).__name__
    frozen = [x.detach() for x in (sigma, deltas, wide)]
    with torch.no_grad():
        fwd = pmrs.composite(sigma, deltas, wide)
    torch.testing.assert_close(fwd.values, pmrs.composite(*frozen, backend="torch").values,
                               rtol=0, atol=1e-5)
    assert torch.equal(fwd.values, pmrs.composite(*frozen, backend="fused").values)
    assert torch.equal(pmrs.composite(*frozen).values, fwd.values)  # no input needs one


def test_gradcheck_fused_float64():
    sigma, deltas, values, _ = make_inputs(r=5, n=7, c=3, requires_grad=True)
    t = torch.rand(5, 7, dtype=torch.float64, requires_grad=True)
    bg = torch.rand(5, 3, dtype=torch.float64, requires_grad=True)

    def fn(s, d, v, tt, b):
        return tuple(pmrs.composite(s, d, v, t=tt, background=b, backend="fused"))

    assert torch.autograd.gradcheck(fn, (sigma, deltas, values, t, bg), eps=1e-6, atol=1e-8)

    def fn_no_t(s, d, v):
        return tuple(pmrs.composite(s, d, v, background=1.0, backend="fused"))

    assert torch.autograd.gradcheck(fn_no_t, (sigma, deltas, values), eps=1e-6, atol=1e-8)


def test_fused_matches_plain_pytorch_float64():
    sigma, deltas, values, t = make_inputs(r=31, n=48, c=16)
    got = pmrs.composite(sigma, deltas, values, t=t, backend="fused")
    for g, w in zip(got, reference(sigma, deltas, values, t)):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-10)


def test_fused_partial_outputs_and_frozen_inputs():
    """Only some outputs in the loss, values frozen: gradients still match autograd."""
    sigma, deltas, values, _ = make_inputs(r=9, n=12, c=4, dtype=torch.float64)
    s1 = sigma.clone().requires_grad_()
    s2 = sigma.clone().requires_grad_()
    pmrs.composite(s1, deltas, values, backend="fused").depth.sum().backward()
    pmrs.composite(s2, deltas, values, backend="torch").depth.sum().backward()
    torch.testing.assert_close(s1.grad, s2.grad, rtol=1e-10, atol=1e-12)


def test_fused_bad_input():
    sigma, deltas, values, _ = make_inputs(dtype=torch.float32)
    bad = sigma.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match=r"^sigma: .*NaN"):
        pmrs.composite(bad, deltas, values, backend="fused")
    neg = deltas.clone()
    neg[0, 0] = -1.0
    with pytest.raises(pmrs.InvalidValueError, match=r"^deltas: .*>= 0"):
        pmrs.composite(sigma, neg, values)
    with pytest.raises(pmrs.DTypeError, match=r"^sigma: .*fused"):
        pmrs.composite(sigma.half(), deltas.half(), values.half(), backend="fused")
    with pytest.raises(pmrs.InvalidValueError, match=r"^backend: "):
        pmrs.composite(sigma, deltas, values, backend="cuda")
    with pytest.raises(pmrs.ArgumentTypeError, match=r"^values: "):
        pmrs.composite(sigma, deltas, "values", backend="fused")


def test_double_backward_through_fused_names_the_torch_backend():
    sigma, deltas, values, _ = make_inputs(r=9, n=12, c=3, dtype=torch.float32,
                                           requires_grad=True)
    out = pmrs.composite(sigma, deltas, values, backend="fused")
    with pytest.raises(pmrs.errors.UnsupportedError, match='backend="torch"'):
        torch.autograd.grad(out.values.sum(), sigma, create_graph=True)
    # The first-order gradient still works, and the torch backend gives the second order.
    out = pmrs.composite(sigma, deltas, values, backend="fused")
    (g,) = torch.autograd.grad(out.values.sum(), sigma)
    assert g.shape == sigma.shape and g.grad_fn is None
    out = pmrs.composite(sigma, deltas, values, backend="torch")
    (g,) = torch.autograd.grad(out.values.sum(), sigma, create_graph=True)
    (gg,) = torch.autograd.grad(g.sum(), sigma)
    assert torch.isfinite(gg).all()
