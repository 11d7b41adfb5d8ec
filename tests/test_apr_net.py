"""APRNet (pmrs._core.AprNet, crate pm_apr::apr): torchvision-compatible VGG-16 / VGG-16-BN
names, plain PyTorch references (torch.nn modules built here) of the three backbones, the pose
head and the DFNet features, gradients, errors."""

from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
import torch.nn.functional as F
from torch import nn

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
    assert net.config == {"feature_dim": 128, "adapt_hidden": 64, "feature_stride": 2,
                          "backbone": "vgg16"}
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


# --- vgg16_bn and compact backbones ------------------------------------------------------------

# torchvision.models.vgg16_bn().features, by hand: conv at i, BatchNorm2d at i + 1, ReLU at
# i + 2; max-pools at 6, 13, 23, 33, 43.
VGG16_BN_CONVS = [
    (0, 3, 64), (3, 64, 64),
    (7, 64, 128), (10, 128, 128),
    (14, 128, 256), (17, 256, 256), (20, 256, 256),
    (24, 256, 512), (27, 512, 512), (30, 512, 512),
    (34, 512, 512), (37, 512, 512), (40, 512, 512),
]
VGG16_BN_POOLS = (6, 13, 23, 33, 43)
VGG16_BN_TAPS = (5, 22, 42)  # the ReLUs of conv1_2, conv3_3, conv5_3
COMPACT_CHANNELS = (32, 32, 64, 64, 128, 128, 256, 256, 256, 256)
COMPACT_TAPS = (1, 5, 9)


class Adapt(nn.Module):
    def __init__(self, c_in: int, hidden: int, dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, hidden, 1)
        self.conv2 = nn.Conv2d(hidden, dim, 5, padding=2)
        self.bn = nn.BatchNorm2d(dim)

    def forward(self, x):
        return self.bn(self.conv2(F.relu(self.conv1(x))))


class RefNet(nn.Module):
    """torch.nn reference: torchvision's vgg16_bn features (by index) or the compact backbone
    (backbone.{k} = conv 3x3 pad 1 no bias, stride 2 for even k, + bn + ReLU), a linear pose head
    on the global average pool, three adaptation blocks."""

    def __init__(self, backbone: str, hidden: int, dim: int) -> None:
        super().__init__()
        self.kind = backbone
        if backbone == "vgg16_bn":
            mods: list[nn.Module] = [None] * 44  # type: ignore[list-item]
            for i, cin, cout in VGG16_BN_CONVS:
                mods[i] = nn.Conv2d(cin, cout, 3, padding=1)
                mods[i + 1] = nn.BatchNorm2d(cout)
                mods[i + 2] = nn.ReLU()
            for i in VGG16_BN_POOLS:
                mods[i] = nn.MaxPool2d(2, 2)
            assert all(m is not None for m in mods)
            self.features = nn.Sequential(*mods)
            taps, last = (64, 256, 512), 512
        else:
            blocks, cin = [], 3
            for k, c in enumerate(COMPACT_CHANNELS):
                blocks.append(nn.Sequential(OrderedDict(
                    conv=nn.Conv2d(cin, c, 3, stride=2 if k % 2 == 0 else 1, padding=1,
                                   bias=False),
                    bn=nn.BatchNorm2d(c), relu=nn.ReLU())))
                cin = c
            self.backbone = nn.ModuleList(blocks)
            taps, last = (32, 128, 256), 256
        self.pose_head = nn.Linear(last, 12)
        self.adapt1, self.adapt2, self.adapt3 = (Adapt(c, hidden, dim) for c in taps)

    def forward(self, images, stride):
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype).view(1, 3, 1, 1)
        x = (images.permute(0, 3, 1, 2) - mean) / std
        taps = []
        if self.kind == "vgg16_bn":
            for i, m in enumerate(self.features):
                x = m(x)
                if i in VGG16_BN_TAPS:
                    taps.append(x)
        else:
            for k, m in enumerate(self.backbone):
                x = m(x)
                if k in COMPACT_TAPS:
                    taps.append(x)
        pose = self.pose_head(x.mean(dim=(2, 3)))
        h, w = images.shape[1] // stride, images.shape[2] // stride
        levels = []
        for t, block in zip(taps, (self.adapt1, self.adapt2, self.adapt3)):
            # Area-average along the dimensions where the tap is larger than the output, adapt,
            # then bilinear up to (h, w) where it is smaller.
            inner = (min(t.shape[2], h), min(t.shape[3], w))
            if inner != tuple(t.shape[2:]):
                t = F.adaptive_avg_pool2d(t, inner)
            y = block(t)
            if tuple(y.shape[2:]) != (h, w):
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
            levels.append(y)
        return pose, torch.stack(levels, 1)


def perturb_all(net: _core.AprNet) -> None:
    """Non-trivial batch norms (backbone ones included) and pose head, in place."""
    v = net.variables()
    bns = {k[: -len(".running_mean")] for k in v if k.endswith(".running_mean")}
    with torch.no_grad():
        for bn in bns:
            v[f"{bn}.running_var"].uniform_(0.5, 2.0)
            v[f"{bn}.weight"].uniform_(0.5, 2.0)
            v[f"{bn}.running_mean"].normal_(0.0, 0.5)
            v[f"{bn}.bias"].normal_(0.0, 0.5)
        v["pose_head.weight"].normal_(0.0, 0.1)


def reference_of(net: _core.AprNet, backbone: str) -> RefNet:
    ref = RefNet(backbone, net.config["adapt_hidden"], net.config["feature_dim"]).double()
    state = {k: t.detach().clone() for k, t in net.variables().items()}
    # The names match torch.nn's exactly; pmrs has no num_batches_tracked.
    assert set(state) == {k for k in ref.state_dict() if not k.endswith(".num_batches_tracked")}
    missing, unexpected = ref.load_state_dict(state, strict=False)
    assert unexpected == []
    assert all(k.endswith(".num_batches_tracked") for k in missing), missing
    return ref


def test_compact_names_and_config():
    net = _core.AprNet(**SMALL, backbone="compact")
    ref = RefNet("compact", 4, 8)
    ours = {k: tuple(t.shape) for k, t in net.variables().items()}
    theirs = {k: tuple(t.shape) for k, t in ref.state_dict().items()
              if not k.endswith("num_batches_tracked")}
    assert ours == theirs
    assert not any(k.startswith("features.") for k in ours)
    assert ours["backbone.0.conv.weight"] == (32, 3, 3, 3)
    assert "backbone.0.conv.bias" not in ours
    assert net.parameter_count() == sum(p.numel() for p in ref.parameters())
    backbone = sum(p.numel() for n, p in ref.named_parameters() if n.startswith("backbone."))
    assert backbone == 2_353_888
    assert net.config == {"feature_dim": 8, "adapt_hidden": 4, "feature_stride": 2,
                          "backbone": "compact"}
    assert "backbone=compact" in repr(net)


def test_vgg16_bn_names_match_torchvision():
    net = _core.AprNet(**SMALL, backbone="vgg16_bn")
    ref = RefNet("vgg16_bn", 4, 8)
    ours = {k: tuple(t.shape) for k, t in net.variables().items()}
    theirs = {k: tuple(t.shape) for k, t in ref.state_dict().items()
              if not k.endswith("num_batches_tracked")}
    assert ours == theirs
    feats = sum(p.numel() for n, p in ref.named_parameters() if n.startswith("features."))
    assert feats == 14_723_136  # torchvision vgg16_bn (138,365,992) less its classifier
    assert net.config["backbone"] == "vgg16_bn"


@pytest.mark.parametrize("backbone,size,stride", [
    ("compact", (45, 80), 2), ("compact", (50, 50), 1), ("compact", (33, 64), 7),
    ("vgg16_bn", (32, 32), 2), ("vgg16_bn", (36, 44), 1),
])
def test_backbones_match_torch_reference_float64(backbone, size, stride):
    torch.manual_seed(0)
    net = _core.AprNet(**SMALL, feature_stride=stride, backbone=backbone, dtype="float64")
    perturb_all(net)
    ref = reference_of(net, backbone)
    images = torch.rand(2, *size, 3, dtype=torch.float64)
    h, w = size[0] // stride, size[1] // stride
    # Eval mode: running statistics.
    ref.eval()
    with torch.no_grad():
        pose, feats = net.forward(images, features=True)
        ref_pose, ref_feats = ref(images, stride)
    assert pose.shape == (2, 12) and feats.shape == (2, 3, 8, h, w)
    torch.testing.assert_close(pose, ref_pose, rtol=0, atol=1e-10)
    torch.testing.assert_close(feats, ref_feats, rtol=0, atol=1e-10)
    # Train mode: batch statistics, running ones updated (momentum 0.1, unbiased variance).
    ref.train()
    with torch.no_grad():
        pose, feats = net.forward(images, train=True, features=True)
        ref_pose, ref_feats = ref(images, stride)
    torch.testing.assert_close(pose, ref_pose, rtol=0, atol=1e-9)
    torch.testing.assert_close(feats, ref_feats, rtol=0, atol=1e-9)
    theirs = ref.state_dict()
    stats = [k for k in net.variables() if "running" in k]
    assert len(stats) == 2 * (13 + 3 if backbone == "vgg16_bn" else 10 + 3)
    for k in stats:
        torch.testing.assert_close(net.variables()[k], theirs[k], rtol=0, atol=1e-10)
    # Eval again, with the updated statistics.
    ref.eval()
    with torch.no_grad():
        pose, _ = net.forward(images)
        ref_pose, _ = ref(images, stride)
    torch.testing.assert_close(pose, ref_pose, rtol=0, atol=1e-10)


@pytest.mark.parametrize("backbone", ["compact", "vgg16_bn"])
def test_split_batch_norm_matches_a_train_then_an_eval_reference(backbone):
    """forward(train_rows=k): the first k images in train mode (their statistics alone update
    the running ones), the rest in eval mode with the updated running statistics; against the
    torch reference run in train mode on the first k images, then in eval mode on the rest."""
    torch.manual_seed(2)
    net = _core.AprNet(**SMALL, feature_stride=2, backbone=backbone, dtype="float64")
    perturb_all(net)
    ref = reference_of(net, backbone)
    images = torch.rand(5, 50, 50, 3, dtype=torch.float64)
    with torch.no_grad():
        pose, feats = net.forward(images, features=True, train_rows=3)
        ref.train()
        p_train, f_train = ref(images[:3], 2)
        ref.eval()
        p_eval, f_eval = ref(images[3:], 2)
    torch.testing.assert_close(pose, torch.cat([p_train, p_eval]), rtol=0, atol=1e-9)
    torch.testing.assert_close(feats, torch.cat([f_train, f_eval]), rtol=0, atol=1e-9)
    theirs = ref.state_dict()
    for k in (k for k in net.variables() if "running" in k):
        torch.testing.assert_close(net.variables()[k], theirs[k], rtol=0, atol=1e-10)
    for bad in (-1, 6):
        with pytest.raises(pmrs.ConfigError, match=rf"train_rows: {bad}: expected 0\.\.=5"):
            net.forward(images, train_rows=bad)
    with pytest.raises(pmrs.ConfigError, match="train_rows: 2 with train=True: give either"):
        net.forward(images, train=True, train_rows=2)


@pytest.mark.parametrize("backbone", ["compact", "vgg16_bn"])
def test_backbone_gradients_flow(backbone):
    from pmrs.apr import AprNet

    torch.manual_seed(1)
    net = AprNet(**SMALL, backbone=backbone)
    images = torch.rand(2, 40, 36, 3)
    out = net(images, train=True, features=True)
    loss = (out.pose * torch.randn_like(out.pose)).sum() \
        + (out.features * torch.randn_like(out.features)).sum()
    loss.backward()
    params = net._m.trainable_variables()
    assert set(params) == {k for k in net.named_parameters() if "running" not in k}
    for name, p in params.items():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_backbone_errors():
    with pytest.raises(pmrs.ConfigError, match=r'^backbone: expected one of "vgg16", '
                                               r'"vgg16_bn", "compact", got "resnet"$'):
        _core.AprNet(backbone="resnet")
    with pytest.raises(pmrs.ConfigError, match="backbone"):
        _core.AprNet(backbone="VGG16")
    with pytest.raises(TypeError):
        _core.AprNet(backbone=16)
    # One value per channel at a batch norm in train mode (compact's 1x1 last stage of a 32x32
    # image, batch 1) is refused as in PyTorch; eval mode works.
    net = _core.AprNet(**SMALL, backbone="compact")
    with pytest.raises(pmrs.ShapeError, match=r"^images: .*backbone\.8\.bn"):
        net.forward(torch.rand(1, 32, 32, 3), train=True)
    net.forward(torch.rand(1, 32, 32, 3))
    net.forward(torch.rand(2, 32, 32, 3), train=True, features=True)


def test_localizer_builds_the_checkpoints_backbone(tmp_path):
    from pmrs.localize import Localizer
    from pmrs.nerf.checkpoint import save_checkpoint

    net = _core.AprNet(feature_dim=8, adapt_hidden=4, feature_stride=4, backbone="compact")
    perturb_all(net)
    state = {"format": "pmrs-apr-1", "apr": {"feature_dim": 8, "feature_stride": 4,
                                             "backbone": "compact"},
             "image_size": [40, 32],
             "world": {"average_c2w": torch.eye(4).tolist(), "scale": 1.0}}
    path = tmp_path / "best.safetensors"
    save_checkpoint(path, net.variables(), state=state)
    loc = Localizer.load(path)
    assert loc.apr.config == {"feature_dim": 8, "adapt_hidden": 4, "feature_stride": 4,
                              "backbone": "compact"}  # adapt_hidden from the tensors
    for k, t in loc.apr.named_parameters().items():
        assert torch.equal(t, net.variables()[k]), k
    images = torch.rand(2, 32, 40, 3)
    torch.testing.assert_close(loc.apr(images).pose, net.forward(images)[0], rtol=0, atol=0)
    # Refinement needs the camera, which this hand-made state leaves out.
    with pytest.raises(pmrs.CheckpointError, match="no intrinsics"):
        loc.localize_batch(images, refine=1)

    # No backbone (older checkpoints): vgg16, which these tensors do not fit.
    del state["apr"]["backbone"]
    save_checkpoint(path, net.variables(), state=state)
    with pytest.raises(pmrs.CheckpointError, match=r"backbone\.\d+\."):
        Localizer.load(path)
    state["apr"]["backbone"] = "resnet"
    save_checkpoint(path, net.variables(), state=state)
    with pytest.raises(pmrs.CheckpointError,
                       match=r"invalid APR state: apr\.backbone: expected one of .*\"resnet\""):
        Localizer.load(path)
