"""pmrs.composite against a plain PyTorch reference, gradcheck, and bad input."""

from __future__ import annotations

import pytest
import torch

import pmrs


def reference(sigma, deltas, values, t=None, background=None):
    """Plain PyTorch volume rendering as in the NeRF code bases (cumprod of 1 - alpha)."""
    alpha = 1.0 - torch.exp(-sigma * deltas)
    ones = torch.ones_like(alpha[:, :1])
    trans = torch.cumprod(torch.cat([ones, 1.0 - alpha[:, :-1]], dim=1), dim=1)
    weights = trans * alpha
    out = (weights[..., None] * values).sum(dim=1)
    opacity = weights.sum(dim=1)
    if t is None:
        t = torch.cat([torch.zeros_like(deltas[:, :1]), torch.cumsum(deltas[:, :-1], dim=1)], 1)
    depth = (weights * t).sum(dim=1)
    if background is not None:
        out = out + (1.0 - opacity)[:, None] * background
    return out, weights, trans, opacity, depth


def make_inputs(r=7, n=11, c=5, dtype=torch.float64, requires_grad=False):
    sigma = (torch.rand(r, n, dtype=dtype) * 2.0 + 0.05).requires_grad_(requires_grad)
    t = torch.sort(torch.rand(r, n, dtype=dtype) * 4.0 + 2.0, dim=1).values
    deltas = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e10)], dim=1)
    deltas = deltas.clamp_min(1e-3)
    if requires_grad:
        deltas = (torch.rand(r, n, dtype=dtype) * 0.5 + 0.01).requires_grad_()
    values = torch.randn(r, n, c, dtype=dtype, requires_grad=requires_grad)
    return sigma, deltas, values, t


@pytest.mark.parametrize("channels", [1, 3, 256])
def test_matches_plain_pytorch_float64(channels):
    sigma, deltas, values, t = make_inputs(r=33, n=64, c=channels)
    bg = torch.rand(channels, dtype=torch.float64)
    for kwargs in ({}, {"t": t}, {"t": t, "background": bg}):
        got = pmrs.composite(sigma, deltas, values, **kwargs)
        want = reference(sigma, deltas, values, kwargs.get("t"), kwargs.get("background"))
        assert isinstance(got, pmrs.Composited)
        assert got[0] is got.values
        assert got.values.shape == (33, channels)
        assert got.weights.shape == got.transmittance.shape == (33, 64)
        assert got.opacity.shape == got.depth.shape == (33,)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=0.0, atol=1e-10)


def test_float32_and_background_forms():
    sigma, deltas, values, _ = make_inputs(dtype=torch.float32)
    want = reference(sigma, deltas, values, background=torch.ones(5))
    for bg in (1.0, [1.0] * 5, torch.ones(5), torch.ones(7, 5)):
        got = pmrs.composite(sigma, deltas, values, background=bg)
        assert got.values.dtype == torch.float32
        torch.testing.assert_close(got.values, want[0], rtol=1e-5, atol=1e-6)


def test_gradcheck_all_inputs():
    sigma, deltas, values, _ = make_inputs(r=4, n=6, c=3, requires_grad=True)
    t = torch.rand(4, 6, dtype=torch.float64, requires_grad=True)
    bg = torch.rand(3, dtype=torch.float64, requires_grad=True)

    def fn(s, d, v, tt, b):
        return tuple(pmrs.composite(s, d, v, t=tt, background=b))

    assert torch.autograd.gradcheck(fn, (sigma, deltas, values, t, bg), eps=1e-6, atol=1e-8)
    assert torch.autograd.gradgradcheck(fn, (sigma, deltas, values, t, bg), eps=1e-6, atol=1e-7)


def test_gradients_match_reference():
    sigma, deltas, values, t = make_inputs(r=9, n=16, c=4, requires_grad=True)
    g_out = torch.randn(9, 4, dtype=torch.float64)
    got = torch.autograd.grad((pmrs.composite(sigma, deltas, values).values * g_out).sum(),
                              (sigma, deltas, values))
    want = torch.autograd.grad((reference(sigma, deltas, values)[0] * g_out).sum(),
                               (sigma, deltas, values))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-10)


def test_bridge_is_zero_copy_and_keeps_the_graph():
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    y = x * 2.0
    z = pmrs._core._bridge_identity(y)
    assert z.data_ptr() == y.data_ptr()
    assert z.grad_fn is not None
    (z * 3.0).sum().backward()
    torch.testing.assert_close(x.grad, torch.full_like(x, 6.0))


def test_version():
    assert isinstance(pmrs.__version__, str) and pmrs.__version__.count(".") == 2


def test_panic_becomes_internal_error():
    with pytest.raises(pmrs.InternalError, match="deliberate panic"):
        pmrs._core._panic_for_test()
    # The interpreter and the module keep working afterwards.
    sigma, deltas, values, _ = make_inputs()
    pmrs.composite(sigma, deltas, values)


def _ok():
    sigma, deltas, values, t = make_inputs(r=3, n=4, c=2)
    return {"sigma": sigma, "deltas": deltas, "values": values}


@pytest.mark.parametrize(
    "arg, bad, exc, words",
    [
        ("sigma", [[1.0, 2.0]], pmrs.ArgumentTypeError, "expected a torch.Tensor, got list"),
        ("values", 3.0, pmrs.ArgumentTypeError, "expected a torch.Tensor, got float"),
        ("sigma", torch.ones(12, dtype=torch.float64), pmrs.ShapeError, "[R, N]"),
        ("deltas", torch.ones(4, 3, dtype=torch.float64), pmrs.ShapeError, "shape [3, 4]"),
        ("values", torch.ones(3, 4, dtype=torch.float64), pmrs.ShapeError, "[R, N, C]"),
        ("values", torch.ones(3, 5, 2, dtype=torch.float64), pmrs.ShapeError, "[3, 4, C]"),
        ("sigma", torch.ones(3, 4, dtype=torch.int64), pmrs.DTypeError, "floating-point"),
        ("deltas", torch.ones(3, 4, dtype=torch.float32), pmrs.DTypeError, "torch.float64"),
        ("values", torch.ones(3, 4, 2, device="meta", dtype=torch.float64), pmrs.DeviceError,
         "cpu or cuda"),
        ("sigma", torch.full((3, 4), float("nan"), dtype=torch.float64), pmrs.InvalidValueError,
         "NaN"),
        ("sigma", -torch.ones(3, 4, dtype=torch.float64), pmrs.InvalidValueError, ">= 0"),
        ("values", torch.full((3, 4, 2), float("inf"), dtype=torch.float64),
         pmrs.InvalidValueError, "NaN or inf"),
    ],
)
def test_bad_input_names_the_argument(arg, bad, exc, words):
    kwargs = _ok()
    kwargs[arg] = bad
    with pytest.raises(exc) as info:
        pmrs.composite(kwargs["sigma"], kwargs["deltas"], kwargs["values"])
    msg = str(info.value)
    assert msg.startswith(f"{arg}:"), msg
    assert words in msg, msg
    assert isinstance(info.value, pmrs.PmError)


def test_empty_batch_and_bad_optional_args():
    z = torch.ones(0, 4, dtype=torch.float64)
    with pytest.raises(pmrs.ShapeError, match=r"^sigma: .*non-empty"):
        pmrs.composite(z, z, torch.ones(0, 4, 2, dtype=torch.float64))
    kw = _ok()
    with pytest.raises(pmrs.ShapeError, match=r"^t: "):
        pmrs.composite(**kw, t=torch.ones(3, 5, dtype=torch.float64))
    with pytest.raises(pmrs.ShapeError, match=r"^background: "):
        pmrs.composite(**kw, background=torch.ones(3, dtype=torch.float64))
    with pytest.raises(pmrs.ArgumentTypeError, match=r"^t: "):
        pmrs.composite(**kw, t="far")
    with pytest.raises(pmrs.ArgumentTypeError, match=r"^sigma: .*strided"):
        pmrs.composite(kw["sigma"].to_sparse(), kw["deltas"], kw["values"])


def test_exception_hierarchy():
    assert issubclass(pmrs.ShapeError, pmrs.PmError) and issubclass(pmrs.ShapeError, ValueError)
    assert issubclass(pmrs.DTypeError, TypeError)
    assert issubclass(pmrs.ArgumentTypeError, TypeError)
    assert issubclass(pmrs.PmFileNotFoundError, FileNotFoundError)
    assert issubclass(pmrs.CheckpointError, pmrs.PmError)
    assert issubclass(pmrs.InternalError, pmrs.PmError)


def test_gil_is_released_during_heavy_work():
    """Another Python thread runs in the middle of a long composite call."""
    import threading
    import time

    sigma, deltas, values, _ = make_inputs(r=4096, n=128, c=96, dtype=torch.float32)
    done = threading.Event()
    span = []

    def worker():
        t0 = time.perf_counter()
        for _ in range(3):
            pmrs.composite(sigma, deltas, values, backend="torch")
        span.append((t0, time.perf_counter()))
        done.set()

    stamps = []
    th = threading.Thread(target=worker)
    th.start()
    while not done.is_set():
        stamps.append(time.perf_counter())
    th.join()
    t0, t1 = span[0]
    middle = [t for t in stamps if t0 + 0.25 * (t1 - t0) < t < t1 - 0.25 * (t1 - t0)]
    # With the GIL held during the calls, this thread could only run at their boundaries.
    assert middle, f"no progress of the main thread during {t1 - t0:.3f} s of compositing"


def test_positional_encoding():
    x = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    y = pmrs.positional_encoding(x, 4)
    freqs = 2.0 ** torch.arange(4, dtype=torch.float64)
    xf = x[..., None, :] * freqs[:, None]
    want = torch.cat([x, torch.stack([xf.sin(), xf.cos()], dim=-2).reshape(4, -1)], dim=-1)
    torch.testing.assert_close(y, want, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(lambda a: pmrs.positional_encoding(a, 3), (x,))
    with pytest.raises(pmrs.ConfigError, match="^n_freqs: "):
        pmrs.positional_encoding(x, 40)
