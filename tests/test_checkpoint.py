"""Tests of ``pmrs.nerf.checkpoint``: round trips, atomic writes, errors, run layout."""

from __future__ import annotations

import copy
import errno
import os
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from pmrs.errors import CheckpointError, CheckpointMismatchError, ConfigError, PmFileNotFoundError
from pmrs.nerf import checkpoint


class Net(torch.nn.Module):
    """float32 Linear layers, a float64 parameter and a non-contiguous buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.lin1 = torch.nn.Linear(4, 8)
        self.lin2 = torch.nn.Linear(8, 3)
        self.scale = torch.nn.Parameter(torch.randn(3, dtype=torch.float64))
        self.register_buffer("table", torch.randn(5, 4).t())  # [4, 5], non-contiguous

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.lin1(x @ self.table @ self.table.t()))
        return self.lin2(h).double() * self.scale


def _tensors(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return dict(net.named_parameters()) | dict(net.named_buffers())


def _train_step(net: Net, opt: torch.optim.Optimizer, x: torch.Tensor) -> None:
    opt.zero_grad()
    loss = (net(x) ** 2).mean()
    loss.backward()
    opt.step()


def _small(tmp_path: Path, name: str = "ck.safetensors", **tensors: torch.Tensor) -> Path:
    path = tmp_path / name
    checkpoint.save_checkpoint(path, tensors or {"w": torch.ones(2, 3)}, state={"step": 1})
    return path


# ----------------------------------------------------------------------------- round trips


def test_round_trip_model_and_adam(tmp_path: Path) -> None:
    net = Net()
    assert not net.table.is_contiguous()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, betas=(0.8, 0.99))
    x = torch.randn(16, 4)
    for _ in range(3):
        _train_step(net, opt, x)

    path = tmp_path / "run" / "checkpoints" / "step-00000003.safetensors"  # parents created
    checkpoint.save_checkpoint(path, _tensors(net), {"adam": opt}, {"global_step": 3})

    # The on-disk layout is the documented one.
    with safe_open(str(path), framework="pt") as f:
        keys = set(f.keys())
        meta = f.metadata()
        step = f.get_tensor("optim/adam/0/step")
    assert meta["pmrs_format"] == "pmrs-checkpoint-1"
    assert "optim/adam" in meta
    assert {"model/lin1.weight", "model/scale", "model/table"} <= keys
    assert {"optim/adam/0/exp_avg", "optim/adam/0/exp_avg_sq", "optim/adam/0/step"} <= keys
    assert step.dtype == torch.float32 and step.dim() == 0 and step.item() == 3.0

    torch.manual_seed(123)
    net2 = Net()
    opt2 = torch.optim.Adam(net2.parameters(), lr=0.5)  # different hyper-parameters
    _train_step(net2, opt2, torch.randn(16, 4))  # and some different state
    params_before = list(net2.parameters())
    table_before = net2.table
    tensors2 = _tensors(net2)
    assert not all(torch.equal(a, tensors2[n]) for n, a in _tensors(net).items())

    state = checkpoint.load_checkpoint(path, tensors2, {"adam": opt2})
    assert state == {"global_step": 3}

    # Same objects, bit-identical values, dtypes preserved.
    assert all(a is b for a, b in zip(params_before, net2.parameters()))
    assert all(a is b for a, b in zip(params_before, opt2.param_groups[0]["params"]))
    assert net2.table is table_before
    for name, t in _tensors(net).items():
        assert torch.equal(t, tensors2[name]), name
        assert t.dtype == tensors2[name].dtype
    assert net2.scale.dtype == torch.float64
    assert opt2.param_groups[0]["lr"] == 1e-2
    assert opt2.param_groups[0]["betas"] == (0.8, 0.99)
    for p, p2 in zip(net.parameters(), net2.parameters()):
        for key, value in opt.state[p].items():
            assert torch.equal(value, opt2.state[p2][key]), key
            assert value.dtype == opt2.state[p2][key].dtype

    # One more step on both: identical, so the whole Adam state (incl. step) was restored.
    x2 = torch.randn(16, 4)
    _train_step(net, opt, x2)
    _train_step(net2, opt2, x2)
    for (name, a), b in zip(net.named_parameters(), net2.parameters()):
        assert torch.equal(a, b), name


def test_read_tensors_cpu_and_dtype(tmp_path: Path) -> None:
    t64 = torch.arange(6, dtype=torch.float64).reshape(2, 3)
    nc = torch.arange(12, dtype=torch.int32).reshape(3, 4).t()
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {"a": t64, "b.nc": nc, "s": torch.tensor(7, dtype=torch.int64)})
    out = checkpoint.read_tensors(path)
    assert set(out) == {"a", "b.nc", "s"}
    assert sorted(checkpoint.read_names(path)) == sorted(out)  # the header's names alone
    assert out["a"].dtype == torch.float64 and torch.equal(out["a"], t64)
    assert out["b.nc"].dtype == torch.int32 and torch.equal(out["b.nc"], nc)
    assert out["s"].shape == () and out["s"].item() == 7
    assert all(t.device.type == "cpu" for t in out.values())


def test_state_round_trip(tmp_path: Path) -> None:
    state = {
        "global_step": 12345,
        "big": 2**62 + 1,
        "lr": 0.1,
        "tiny": 1e-300,
        "name": "lego – nerf-h ✓",
        "flags": [True, False, None],
        "config": {"nerf": {"layers": [8, 256], "skips": [4]}, "seeds": {"torch": 0, "numpy": 7}},
        "history": [[1, 0.5], [2, 0.25]],
    }
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {}, state=state)
    assert checkpoint.load_checkpoint(path) == state
    assert checkpoint.read_state(path) == state
    assert checkpoint.read_tensors(path) == {}


def test_state_not_json_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "ck.safetensors"
    with pytest.raises(CheckpointError, match="state"):
        checkpoint.save_checkpoint(path, {"w": torch.ones(1)}, state={"bad": object()})
    assert not path.exists()


def test_tied_and_view_tensors_can_be_saved(tmp_path: Path) -> None:
    base = torch.randn(4, 4)
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {"base": base, "tied": base, "view": base[1:, ::2]})
    out = checkpoint.read_tensors(path)
    assert torch.equal(out["tied"], base) and torch.equal(out["view"], base[1:, ::2])


# ----------------------------------------------------------------------------- atomicity


@pytest.mark.parametrize("broken", ["replace", "fsync"])
def test_failed_save_leaves_old_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, broken: str) -> None:
    path = _small(tmp_path)
    old_bytes = path.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, broken, boom)
    with pytest.raises(CheckpointError, match="ck.safetensors"):
        checkpoint.save_checkpoint(path, {"w": torch.zeros(2, 3)}, state={"step": 2})
    monkeypatch.undo()

    assert path.read_bytes() == old_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.safetensors"]
    assert torch.equal(checkpoint.read_tensors(path)["w"], torch.ones(2, 3))


def test_failed_first_save_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(CheckpointError):
        checkpoint.save_checkpoint(tmp_path / "new.safetensors", {"w": torch.ones(1)})
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []


def test_save_overwrites(tmp_path: Path) -> None:
    path = _small(tmp_path)
    checkpoint.save_checkpoint(path, {"w": torch.full((2, 3), 5.0)}, state={"step": 2})
    assert checkpoint.read_state(path) == {"step": 2}
    assert torch.equal(checkpoint.read_tensors(path)["w"], torch.full((2, 3), 5.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.safetensors"]


# ----------------------------------------------------------------------------- errors


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.safetensors"
    for fn in (checkpoint.load_checkpoint, checkpoint.read_tensors, checkpoint.read_state):
        with pytest.raises(FileNotFoundError) as info:
            fn(path)
        assert isinstance(info.value, PmFileNotFoundError)
        assert info.value.filename == str(path)
        assert info.value.errno == errno.ENOENT


def test_garbage_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.safetensors"
    path.write_bytes(b"this is not a safetensors file at all" * 3)
    with pytest.raises(CheckpointError) as info:
        checkpoint.load_checkpoint(path)
    assert str(path) in str(info.value)
    assert "safetensors" in str(info.value)
    with pytest.raises(CheckpointError, match="garbage.safetensors"):
        checkpoint.read_tensors(path)


def test_safetensors_without_pmrs_format(tmp_path: Path) -> None:
    path = tmp_path / "plain.safetensors"
    save_file({"w": torch.ones(2)}, str(path), metadata={"foo": "bar"})
    with pytest.raises(CheckpointMismatchError, match="pmrs_format") as info:
        checkpoint.load_checkpoint(path)
    assert str(path) in str(info.value)


def test_missing_unexpected_and_mismatched_tensors(tmp_path: Path) -> None:
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(
        path, {"a": torch.ones(2, 3), "b": torch.ones(4), "old": torch.ones(1), "c": torch.ones(2)}
    )

    def targets(**overrides: torch.Tensor) -> dict[str, torch.Tensor]:
        base = {"a": torch.zeros(2, 3), "b": torch.zeros(4), "old": torch.zeros(1), "c": torch.zeros(2)}
        return {k: v for k, v in (base | overrides).items() if v is not None}

    missing = targets(new=torch.zeros(3))
    with pytest.raises(CheckpointMismatchError, match="missing tensors 'new'") as info:
        checkpoint.load_checkpoint(path, missing)
    assert str(path) in str(info.value)

    unexpected = targets()
    del unexpected["old"]
    with pytest.raises(CheckpointMismatchError, match="unexpected tensors 'old'"):
        checkpoint.load_checkpoint(path, unexpected)

    wrong_shape = targets(a=torch.zeros(3, 2))
    with pytest.raises(CheckpointMismatchError, match=r"shape mismatch for 'a' \(expected \[3, 2\], found \[2, 3\]\)"):
        checkpoint.load_checkpoint(path, wrong_shape)
    # Nothing was modified by the failed load.
    assert all(not t.any() for t in wrong_shape.values())

    wrong_dtype = targets(b=torch.zeros(4, dtype=torch.float64))
    with pytest.raises(CheckpointMismatchError, match=r"dtype mismatch for 'b' \(expected torch.float64, found torch.float32\)"):
        checkpoint.load_checkpoint(path, wrong_dtype)


def test_many_missing_names_are_truncated(tmp_path: Path) -> None:
    path = _small(tmp_path)
    tensors = {"w": torch.zeros(2, 3)} | {f"t{i}": torch.zeros(1) for i in range(8)}
    with pytest.raises(CheckpointError) as info:
        checkpoint.load_checkpoint(path, tensors)
    message = str(info.value)
    assert "'t0'" in message and "'t4'" in message and "'t5'" not in message
    assert "and 3 more" in message


def test_non_strict_loads_intersection(tmp_path: Path) -> None:
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {"a": torch.full((2,), 3.0), "gone": torch.ones(1), "d": torch.ones(2)})
    tensors = {"a": torch.zeros(2), "fresh": torch.zeros(3), "d": torch.zeros(2, dtype=torch.float64)}
    checkpoint.load_checkpoint(path, tensors, strict=False)
    assert torch.equal(tensors["a"], torch.full((2,), 3.0))
    assert torch.equal(tensors["fresh"], torch.zeros(3))  # untouched
    assert tensors["d"].dtype == torch.float64 and torch.equal(tensors["d"], torch.ones(2, dtype=torch.float64))

    with pytest.raises(CheckpointError, match="shape mismatch for 'a'"):
        checkpoint.load_checkpoint(path, {"a": torch.zeros(5)}, strict=False)


def test_optimizer_errors(tmp_path: Path) -> None:
    w = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([w])
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {"w": w}, {"adam": opt})

    other = torch.optim.Adam([torch.nn.Parameter(torch.ones(3))])
    with pytest.raises(CheckpointMismatchError, match="no optimizer 'pose'") as info:
        checkpoint.load_checkpoint(path, {"w": w}, {"pose": other})
    assert "'adam'" in str(info.value) and str(path) in str(info.value)

    two = torch.optim.Adam([torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2))])
    with pytest.raises(CheckpointMismatchError, match=r"group sizes \[2\], found \[1\]"):
        checkpoint.load_checkpoint(path, {"w": w}, {"adam": two})


def test_optimizer_that_fails_to_load_modifies_nothing(tmp_path: Path) -> None:
    """Another optimizer type's state is only rejected by torch while it loads (Adam's
    ``step``): the model tensors and every optimizer are then left as they were."""
    w = torch.nn.Parameter(torch.ones(3))
    sgd = torch.optim.SGD([w], lr=0.1, momentum=0.9)
    w.grad = torch.ones(3)
    sgd.step()
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, {"w": w}, {"a": torch.optim.SGD([w], lr=0.1), "b": sgd})
    v = torch.nn.Parameter(torch.zeros(3))
    first = torch.optim.SGD([v], lr=0.5)  # loads, then is put back when "b" fails
    adam = torch.optim.Adam([v])
    v.grad = torch.ones(3)
    adam.step()
    before = (copy.deepcopy(first.state_dict()), copy.deepcopy(adam.state_dict()), v.detach().clone())
    with pytest.raises(CheckpointMismatchError, match="cannot restore optimizer 'b'"):
        checkpoint.load_checkpoint(path, {"w": v}, {"a": first, "b": adam})
    assert torch.equal(v.detach(), before[2])
    assert first.state_dict()["param_groups"][0]["lr"] == 0.5
    after = adam.state_dict()
    assert after["param_groups"] == before[1]["param_groups"]
    assert all(torch.equal(after["state"][0][k], before[1]["state"][0][k])
               for k in before[1]["state"][0])
    adam.step()  # still usable


# ----------------------------------------------------------------------------- run layout


def test_checkpoint_path(tmp_path: Path) -> None:
    assert checkpoint.checkpoint_path(tmp_path, 42) == tmp_path / "checkpoints" / "step-00000042.safetensors"
    assert checkpoint.checkpoint_path(str(tmp_path), 123456789).name == "step-123456789.safetensors"
    with pytest.raises(ValueError):
        checkpoint.checkpoint_path(tmp_path, -1)


def test_latest_and_prune(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert checkpoint.latest_checkpoint(run) is None
    (run / "checkpoints").mkdir(parents=True)
    assert checkpoint.latest_checkpoint(run) is None

    def save(step: int) -> Path:
        path = checkpoint.checkpoint_path(run, step)
        checkpoint.save_checkpoint(path, {"w": torch.full((1,), float(step))}, state={"global_step": step})
        return path

    paths = {step: save(step) for step in (5, 100, 20, 7)}
    (run / "checkpoints" / ".step-00000999.safetensors.abc.tmp").write_bytes(b"partial")
    (run / "checkpoints" / "notes.txt").write_text("keep me")
    assert checkpoint.latest_checkpoint(run) == paths[100]

    last = run / "checkpoints" / "last.safetensors"
    checkpoint.save_checkpoint(last, {"w": torch.zeros(1)}, state={"global_step": 50})
    assert checkpoint.latest_checkpoint(run) == paths[100]
    checkpoint.save_checkpoint(last, {"w": torch.zeros(1)}, state={"global_step": 100})
    assert checkpoint.latest_checkpoint(run) == last  # ties go to last.safetensors
    checkpoint.save_checkpoint(last, {"w": torch.zeros(1)}, state={"global_step": 150})
    assert checkpoint.latest_checkpoint(run) == last

    removed = checkpoint.prune_checkpoints(run, keep=2)
    assert removed == [paths[5], paths[7]]
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == [
        ".step-00000999.safetensors.abc.tmp",
        "last.safetensors",
        "notes.txt",
        "step-00000020.safetensors",
        "step-00000100.safetensors",
    ]
    assert checkpoint.prune_checkpoints(run, keep=5) == []
    with pytest.raises(ValueError):
        checkpoint.prune_checkpoints(run, keep=-1)

    assert checkpoint.prune_checkpoints(run, keep=0) == [paths[20], paths[100]]
    assert checkpoint.latest_checkpoint(run) == last
    last.unlink()
    assert checkpoint.latest_checkpoint(run) is None


def test_resume_sets_aside_unreadable_but_not_mismatched_checkpoints(tmp_path: Path) -> None:
    """resume_checkpoint: a corrupt newest checkpoint is renamed ``.corrupt`` and the one
    before it loads; a readable one written for another model is a ConfigError naming the
    file and the tensors, and no file is renamed or removed."""
    run = tmp_path / "run"
    for step in (1, 2):
        checkpoint.save_checkpoint(checkpoint.checkpoint_path(run, step),
                                   {"w": torch.full((2,), float(step))},
                                   state={"global_step": step})
    newest = checkpoint.checkpoint_path(run, 2)
    data = newest.read_bytes()
    # Another model (a tensor it lacks, a shape it has not): nothing is set aside.
    for tensors, what in (({"w": torch.zeros(2), "v": torch.zeros(1)}, "missing tensors 'v'"),
                          ({"w": torch.zeros(3)}, "shape mismatch for 'w'")):
        before = sorted(p.name for p in (run / "checkpoints").iterdir())
        with pytest.raises(ConfigError, match=what) as info:
            checkpoint.resume_checkpoint(run, tensors)
        assert str(newest) in str(info.value) and "fresh run directory" in str(info.value)
        assert isinstance(info.value.__cause__, CheckpointMismatchError)
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before
        assert newest.read_bytes() == data
    # A valid file of another format (a later version's): an error too, nothing set aside.
    other = checkpoint.checkpoint_path(run, 3)
    save_file({"w": torch.ones(2)}, str(other), metadata={"pmrs_format": "pmrs-checkpoint-v999"})
    with pytest.raises(ConfigError, match="unsupported format"):
        checkpoint.resume_checkpoint(run, {"w": torch.zeros(2)})
    assert other.is_file()
    other.unlink()
    # The model it was written for loads the newest.
    w = {"w": torch.zeros(2)}
    path, state = checkpoint.resume_checkpoint(run, w)
    assert path == newest and state["global_step"] == 2 and torch.equal(w["w"], torch.full((2,), 2.0))
    # Cut short: set aside with a warning, and the one before it loads.
    newest.write_bytes(data[: len(data) // 3])
    with pytest.warns(RuntimeWarning, match="cannot be read"):
        path, state = checkpoint.resume_checkpoint(run, w)
    assert path == checkpoint.checkpoint_path(run, 1) and state["global_step"] == 1
    assert (run / "checkpoints" / (newest.name + ".corrupt")).is_file() and not newest.exists()


def test_last_without_step_ranks_lowest(tmp_path: Path) -> None:
    run = tmp_path
    last = run / "checkpoints" / "last.safetensors"
    checkpoint.save_checkpoint(last, {"w": torch.zeros(1)}, state={"epoch": 3})
    assert checkpoint.latest_checkpoint(run) == last  # the only one
    numbered = checkpoint.checkpoint_path(run, 1)
    checkpoint.save_checkpoint(numbered, {"w": torch.zeros(1)})
    assert checkpoint.latest_checkpoint(run) == numbered


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_load_into_cuda(tmp_path: Path) -> None:
    net = Net()
    opt = torch.optim.Adam(net.parameters())
    _train_step(net, opt, torch.randn(8, 4))
    path = tmp_path / "ck.safetensors"
    checkpoint.save_checkpoint(path, _tensors(net), {"adam": opt})
    net_cuda = Net().cuda()
    opt_cuda = torch.optim.Adam(net_cuda.parameters())
    checkpoint.load_checkpoint(path, _tensors(net_cuda), {"adam": opt_cuda})
    for name, t in _tensors(net).items():
        assert torch.equal(t, _tensors(net_cuda)[name].cpu()), name
    p = next(net_cuda.parameters())
    assert opt_cuda.state[p]["exp_avg"].device.type == "cuda"
    # Saving from CUDA tensors writes CPU tensors.
    checkpoint.save_checkpoint(path, _tensors(net_cuda), {"adam": opt_cuda})
    assert all(t.device.type == "cpu" for t in checkpoint.read_tensors(path).values())
