"""APRNet (pmrs._core.AprNet, crate pm_apr::apr): torchvision-compatible VGG-16 names, a plain
PyTorch reference of the pose head and the DFNet features, gradients, errors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import pmrs
from pmrs import _core

SMALL = dict(feature_dim=8, adapt_hidden=4)

# torchvision.models.vgg16().features: (index, in channels, out channels) of each 3x3 conv;
# the other indices are ReLUs and the max-pools 4, 9, 16, 23, 30. Written out by hand.
VGG16_CONVS = [
    (0, 3, 64), (2, 64, 64),
    (5, 64, 128), (7, 128, 128),
    (10, 128, 256), (12, 256, 256), (14, 256, 256),
    (17, 256, 512), (19, 512, 512), (21, 512, 512),
    (24, 512, 512), (26, 512, 512), (28, 512, 512),
]
POOL_AFTER = {2, 7, 14, 21, 28}
TAPS = {2: 1, 14: 2, 28: 3}  # conv1_2, conv3_3, conv5_3 -> adapt{1,2,3}
TORCHVISION_VGG16_FEATURES = {
    name: shape
    for i, cin, cout in VGG16_CONVS
    for name, shape in ((f"features.{i}.weight", (cout, cin, 3, 3)), (f"features.{i}.bias", (cout,)))
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def ref_forward(v: dict[str, torch.Tensor], images: torch.Tensor, stride: int, train: bool = False):
    """Plain PyTorch APRNet from the model's named variables: (pose, features)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype).view(1, 3, 1, 1)
    x = (images.permute(0, 3, 1, 2) - mean) / std
    taps = []
    for i, _, _ in VGG16_CONVS:
        x = F.relu(F.conv2d(x, v[f"features.{i}.weight"], v[f"features.{i}.bias"], padding=1))
        if i in TAPS:
            taps.append(x)
        if i in POOL_AFTER:
            x = F.max_pool2d(x, 2, 2)
    pose = F.linear(F.adaptive_avg_pool2d(x, 1).flatten(1), v["pose_head.weight"], v["pose_head.bias"])
    h, w = images.shape[1] // stride, images.shape[2] // stride
    levels = []
    for k, t in enumerate(taps, start=1):
        p = lambda n: v[f"adapt{k}.{n}"]  # noqa: E731
        if t.shape[2] > h or t.shape[3] > w:
            t = F.adaptive_avg_pool2d(t, (h, w))
        y = F.relu(F.conv2d(t, p("conv1.weight"), p("conv1.bias")))
        y = F.conv2d(y, p("conv2.weight"), p("conv2.bias"), padding=2)
        y = F.batch_norm(y, p("bn.running_mean"), p("bn.running_var"), p("bn.weight"),
                         p("bn.bias"), training=train, momentum=0.1, eps=1e-5)
        if y.shape[2:] != (h, w):
            y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
        levels.append(y)
    return pose, torch.stack(levels, 1)


def perturb(net: _core.AprNet) -> None:
    """Non-trivial batch norms and pose head, in place through the aliasing variables()."""
    with torch.no_grad():
        for name, t in net.variables().items():
            if name.endswith("running_var") or name.endswith("bn.weight"):
                t.uniform_(0.5, 2.0)
            elif name.endswith("running_mean") or name.endswith("bn.bias"):
                t.normal_(0.0, 0.5)
            elif name == "pose_head.weight":
                t.normal_(0.0, 0.1)


def test_backbone_names_match_torchvision_vgg16():
    net = _core.AprNet()
    shapes = {k: tuple(t.shape) for k, t in net.variables().items()}
    backbone = {k: s for k, s in shapes.items() if k.startswith("features.")}
    assert backbone == TORCHVISION_VGG16_FEATURES
    rest = {k: s for k, s in shapes.items() if not k.startswith("features.")}
    expected = {"pose_head.weight": (12, 512), "pose_head.bias": (12,)}
    for k, cin in ((1, 64), (2, 256), (3, 512)):
        expected |= {
            f"adapt{k}.conv1.weight": (64, cin, 1, 1), f"adapt{k}.conv1.bias": (64,),
            f"adapt{k}.conv2.weight": (128, 64, 5, 5), f"adapt{k}.conv2.bias": (128,),
            f"adapt{k}.bn.weight": (128,), f"adapt{k}.bn.bias": (128,),
            f"adapt{k}.bn.running_mean": (128,), f"adapt{k}.bn.running_var": (128,),
        }
    assert rest == expected
    assert list(shapes) == sorted(shapes)
    trainable = net.trainable_variables()
    assert set(trainable) == {k for k in shapes if "running" not in k}
    assert net.parameter_count() == sum(t.numel() for t in trainable.values())
    assert sum(backbone[k][0] * (1 if k.endswith("bias") else backbone[k][1] * 9)
               for k in backbone) == 14_714_688
    assert net.config == {"feature_dim": 128, "adapt_hidden": 64, "feature_stride": 2}
    assert (net.dtype, net.device) == ("float32", "cpu")
    assert repr(net).startswith("AprNet(feature_dim=128")
    assert _core.AprNet(dtype="float64").variables()["adapt1.bn.running_var"].dtype == torch.float64


def test_matches_plain_pytorch_reference_float64():
    net = _core.AprNet(**SMALL, feature_stride=2, dtype="float64")
    perturb(net)
    v = net.variables()
    images = torch.rand(2, 32, 48, 3, dtype=torch.float64)
    with torch.no_grad():
        pose, feats = net.forward(images, features=True)
        ref_pose, ref_feats = ref_forward(v, images, stride=2)
        pose_only, none = net.forward(images)
    assert none is None
    assert pose.shape == (2, 12) and feats.shape == (2, 3, 8, 16, 24)
    torch.testing.assert_close(pose, ref_pose, rtol=0, atol=1e-10)
    torch.testing.assert_close(feats, ref_feats, rtol=0, atol=1e-10)
    torch.testing.assert_close(pose_only, pose, rtol=0, atol=0)


def test_train_mode_batch_norm_matches_reference():
    net = _core.AprNet(**SMALL, feature_stride=1, dtype="float64")
    perturb(net)
    v = {k: t.detach().clone() for k, t in net.variables().items()}
    images = torch.rand(2, 32, 32, 3, dtype=torch.float64)
    with torch.no_grad():
        pose, feats = net.forward(images, train=True, features=True)
        ref_pose, ref_feats = ref_forward(v, images, stride=1, train=True)  # updates v's stats
    torch.testing.assert_close(pose, ref_pose, rtol=0, atol=1e-10)
    torch.testing.assert_close(feats, ref_feats, rtol=0, atol=1e-10)
    after = net.variables()
    for k in (f"adapt{i}.bn.{s}" for i in (1, 2, 3) for s in ("running_mean", "running_var")):
        torch.testing.assert_close(after[k], v[k], rtol=0, atol=1e-12)


def test_gradients_reach_every_trainable_variable():
    net = _core.AprNet(**SMALL)
    images = torch.rand(1, 32, 32, 3, requires_grad=True)
    pose, feats = net.forward(images, train=True, features=True)
    # Random weights: a plain sum of batch-normalised maps has no gradient in train mode.
    loss = pose.sum() + (feats * torch.randn_like(feats)).sum()
    params = net.trainable_variables()
    grads = torch.autograd.grad(loss, [images, *params.values()])
    assert grads[0].abs().sum() > 0
    for (name, _), g in zip(params.items(), grads[1:]):
        assert g is not None and g.abs().sum() > 0, name
    for name, t in net.variables().items():
        assert t.requires_grad == ("running" not in name), name

    net.set_trainable(False)
    assert not any(t.requires_grad for t in net.variables().values())
    pose, _ = net.forward(images.detach())
    assert not pose.requires_grad
    net.set_trainable(True)
    assert all(t.requires_grad for t in net.trainable_variables().values())


def test_load_variables_round_trip_and_errors():
    a = _core.AprNet(**SMALL)
    b = _core.AprNet(**SMALL)
    perturb(a)
    named = {k: t.detach().clone() for k, t in a.variables().items()}
    b.load_variables(named)
    for k, t in b.variables().items():
        assert torch.equal(t, named[k]), k
    missing = dict(named)
    del missing["adapt2.bn.running_mean"]
    with pytest.raises(pmrs.ConfigError, match="adapt2.bn.running_mean: missing"):
        b.load_variables(missing)
    with pytest.raises(pmrs.ConfigError, match="features.0.weight.*shape"):
        b.load_variables(named | {"features.0.weight": torch.zeros(1)})
    with pytest.raises(pmrs.ConfigError, match="classifier.0.weight"):
        b.load_variables(named | {"classifier.0.weight": torch.zeros(1)})
    with pytest.raises(pmrs.ArgumentTypeError, match="pose_head.bias"):
        b.load_variables(named | {"pose_head.bias": [0.0] * 12})


def test_errors_name_the_argument():
    net = _core.AprNet(**SMALL)
    for bad in (torch.rand(32, 32, 3), torch.rand(1, 3, 32, 32), torch.rand(1, 31, 40, 3),
                torch.rand(1, 40, 16, 3), torch.rand(0, 32, 32, 3)):
        with pytest.raises(pmrs.ShapeError, match="^images: "):
            net.forward(bad, features=True)
    for bad in (torch.zeros(1, 32, 32, 3, dtype=torch.int64), torch.rand(1, 32, 32, 3).double()):
        with pytest.raises(pmrs.DTypeError, match="^images: "):
            net.forward(bad)
    with pytest.raises(pmrs.ArgumentTypeError, match="images"):
        net.forward([[0.0]])
    with pytest.raises(pmrs.ConfigError, match="feature_dim"):
        _core.AprNet(feature_dim=0)
    with pytest.raises(pmrs.ConfigError, match="feature_stride"):
        _core.AprNet(feature_stride=64)
    with pytest.raises(pmrs.DTypeError, match="dtype"):
        _core.AprNet(dtype="float16")
    with pytest.raises(pmrs.DeviceError, match="device"):
        _core.AprNet(device="tpu")
    with pytest.raises(TypeError):
        _core.AprNet(8)  # keyword-only
