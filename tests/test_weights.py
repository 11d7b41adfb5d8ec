"""Tests of ``pmrs.weights``: importing torchvision VGG-16 weights and loading them into an APR."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from pmrs.errors import CheckpointError, ConfigError, PmFileNotFoundError
from pmrs.nerf.checkpoint import read_state, read_tensors, save_checkpoint
from pmrs.weights import VGG16_FEATURES, VGG16_PARAMETERS, import_vgg16, load_backbone_into

# Real classifier shapes are (4096, 25088), ... (~480 MB); the importer ignores the
# classifier, so tiny stand-ins keep the test fast.
CLASSIFIER = {
    "classifier.0.weight": (8, 16),
    "classifier.0.bias": (8,),
    "classifier.3.weight": (8, 8),
    "classifier.3.bias": (8,),
    "classifier.6.weight": (10, 8),
    "classifier.6.bias": (10,),
}


def _random(shapes: dict[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {name: torch.randn(shape, generator=g) for name, shape in shapes.items()}


@pytest.fixture(scope="module")
def vgg(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A fake torchvision VGG-16 state dict (~58 MB of conv weights), saved once per module."""
    root = tmp_path_factory.mktemp("vgg")
    features = _random(VGG16_FEATURES, 1)
    sd = features | _random(CLASSIFIER, 2)
    pth = root / "vgg16-397923af.pth"
    torch.save(sd, pth)
    # The safetensors variant is float16 with DataParallel names: checks conversion + prefix.
    st = root / "vgg16-half.safetensors"
    save_file({f"module.{k}": v.half() for k, v in sd.items()}, str(st))
    return {"features": features, "pth": pth, "safetensors": st, "root": root}


def _small(tmp_path: Path, sd: dict[str, torch.Tensor], name: str = "w.pth") -> Path:
    path = tmp_path / name
    torch.save(sd, path)
    return path


def test_expected_names() -> None:
    assert len(VGG16_FEATURES) == 26
    assert VGG16_FEATURES["features.0.weight"] == (64, 3, 3, 3)
    assert VGG16_FEATURES["features.28.bias"] == (512,)
    assert VGG16_PARAMETERS == 14_714_688


def test_import_pth(vgg: dict, tmp_path: Path) -> None:
    dst = tmp_path / "out" / "vgg16.safetensors"
    report = import_vgg16(vgg["pth"], dst)
    assert report["tensors"] == 26
    assert report["dropped"] == 6
    assert report["parameters"] == VGG16_PARAMETERS
    out = read_tensors(dst)
    assert set(out) == set(VGG16_FEATURES)
    for name, t in vgg["features"].items():
        assert out[name].dtype == torch.float32
        assert out[name].is_contiguous()
        assert torch.equal(out[name], t), name
    assert read_state(dst) == {
        "kind": "vgg16-backbone",
        "source": str(vgg["pth"]),
        "format": "torchvision",
    }


def test_import_safetensors_half_with_module_prefix(vgg: dict, tmp_path: Path) -> None:
    dst = tmp_path / "vgg16.safetensors"
    report = import_vgg16(str(vgg["safetensors"]), str(dst))
    assert report["tensors"] == 26 and report["dropped"] == 6
    out = read_tensors(dst)
    for name, t in vgg["features"].items():
        assert out[name].dtype == torch.float32
        assert torch.equal(out[name], t.half().float()), name


@pytest.mark.parametrize("wrapper", ["state_dict", "model"])
@pytest.mark.parametrize("prefix", ["module.", "backbone.", "vgg.", "module.backbone."])
def test_wrappers_and_prefixes(tmp_path: Path, wrapper: str, prefix: str) -> None:
    # Small stand-in tensors of the right names but wrong shapes: the error proves the names
    # were recognised (mis-shaped, not missing) without writing 58 MB per case.
    sd = {f"{prefix}{n}": torch.zeros(1) for n in VGG16_FEATURES}
    src = _small(tmp_path, {wrapper: sd, "epoch": 3})
    with pytest.raises(CheckpointError) as info:
        import_vgg16(src, tmp_path / "out.safetensors")
    msg = str(info.value)
    assert "mis-shaped" in msg and "missing" not in msg
    assert f"'{prefix}features.0.weight' (expected [64, 3, 3, 3], found [1])" in msg
    assert not (tmp_path / "out.safetensors").exists()


def test_missing_and_misshaped(tmp_path: Path) -> None:
    sd = _random({"features.0.weight": (64, 3, 5, 5), "features.0.bias": (64,)}, 3)
    sd |= _random(CLASSIFIER, 4)
    src = _small(tmp_path, sd)
    with pytest.raises(CheckpointError) as info:
        import_vgg16(src, tmp_path / "out.safetensors")
    msg = str(info.value)
    assert "missing 24 tensor(s)" in msg
    assert "features.2.weight" in msg and "features.28.bias" in msg
    assert "'features.0.weight' (expected [64, 3, 3, 3], found [64, 3, 5, 5])" in msg
    assert "features.0.bias," not in msg  # present and well-shaped: not listed
    assert not (tmp_path / "out.safetensors").exists()


def test_vgg16_bn_refused(tmp_path: Path) -> None:
    sd = {
        "features.0.weight": torch.zeros(64, 3, 3, 3),
        "features.0.bias": torch.zeros(64),
        "features.1.weight": torch.ones(64),
        "features.1.bias": torch.zeros(64),
        "features.1.running_mean": torch.zeros(64),
        "features.1.running_var": torch.ones(64),
        "features.1.num_batches_tracked": torch.tensor(0),
    }
    with pytest.raises(CheckpointError, match="vgg16_bn") as info:
        import_vgg16(_small(tmp_path, sd), tmp_path / "out.safetensors")
    assert "VGG-16" in str(info.value) and "vgg16-397923af" in str(info.value)
    # Batch-norm buffers stripped: features.1.weight still gives it away.
    sd = {k: v for k, v in sd.items() if "running" not in k and "num_batches" not in k}
    with pytest.raises(CheckpointError, match="vgg16_bn"):
        import_vgg16(_small(tmp_path, sd, "nobuf.pth"), tmp_path / "out.safetensors")


def test_missing_file(tmp_path: Path) -> None:
    src = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError) as info:
        import_vgg16(src, tmp_path / "out.safetensors")
    assert isinstance(info.value, PmFileNotFoundError)
    assert info.value.errno == errno.ENOENT
    assert info.value.filename == str(src)


def test_bad_suffix(tmp_path: Path) -> None:
    src = tmp_path / "vgg16.npz"
    src.write_bytes(b"")
    with pytest.raises(ConfigError) as info:
        import_vgg16(src, tmp_path / "out.safetensors")
    msg = str(info.value)
    assert "'.npz'" in msg and ".pth" in msg and ".safetensors" in msg


def test_unreadable_sources(tmp_path: Path) -> None:
    bad_pth = tmp_path / "junk.pth"
    bad_pth.write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match="junk.pth"):
        import_vgg16(bad_pth, tmp_path / "out.safetensors")
    bad_st = tmp_path / "junk.safetensors"
    bad_st.write_bytes(b"\x00" * 16)
    with pytest.raises(CheckpointError, match="junk.safetensors"):
        import_vgg16(bad_st, tmp_path / "out.safetensors")
    not_dict = _small(tmp_path, [torch.zeros(1)], "list.pth")  # type: ignore[arg-type]
    with pytest.raises(CheckpointError, match="state dict"):
        import_vgg16(not_dict, tmp_path / "out.safetensors")


def test_load_backbone_into(vgg: dict, tmp_path: Path) -> None:
    dst = tmp_path / "vgg16.safetensors"
    import_vgg16(vgg["pth"], dst)
    params = {n: torch.zeros(s, requires_grad=True) for n, s in VGG16_FEATURES.items()}
    params["head.weight"] = torch.zeros(3, 4, requires_grad=True)
    before = {n: t for n, t in params.items()}
    assert load_backbone_into(params, dst) == 26
    for name, t in vgg["features"].items():
        assert params[name] is before[name]  # in place
        assert params[name].requires_grad
        assert torch.equal(params[name].detach(), t), name
    assert torch.count_nonzero(params["head.weight"]) == 0

    # A shape mismatch is reported and nothing is copied.
    fresh = {n: torch.zeros(s) for n, s in VGG16_FEATURES.items()}
    fresh["features.28.bias"] = torch.zeros(256)
    with pytest.raises(CheckpointError) as info:
        load_backbone_into(fresh, dst)
    assert "'features.28.bias' (model [256], checkpoint [512])" in str(info.value)
    assert all(torch.count_nonzero(t) == 0 for t in fresh.values())


def test_load_backbone_missing(tmp_path: Path) -> None:
    partial = tmp_path / "partial.safetensors"
    save_checkpoint(partial, {"features.0.weight": torch.ones(64, 3, 3, 3)})
    params = {n: torch.zeros(s) for n, s in VGG16_FEATURES.items()}
    with pytest.raises(CheckpointError) as info:
        load_backbone_into(params, partial)
    msg = str(info.value)
    assert "missing from the checkpoint" in msg and "features.0.bias" in msg
    assert torch.count_nonzero(params["features.0.weight"]) == 0

    del params["features.2.bias"]
    with pytest.raises(CheckpointError, match=r"missing from the model: features\.2\.bias"):
        load_backbone_into(params, partial)

    with pytest.raises(PmFileNotFoundError):
        load_backbone_into(params, tmp_path / "absent.safetensors")
