"""pmrs.synthetic: the built-in room rendered exactly, its trajectories and the 7-Scenes writer."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
import torch

import pmrs
from pmrs import synthetic
from pmrs.camera import Intrinsics

# Odd image size: the centre pixel's centre lies exactly on the principal point.
ODD = Intrinsics(140.0, 140.0, 80.5, 60.5, 161, 121)


def pose(eye: tuple[float, float, float], rot: torch.Tensor | None = None) -> torch.Tensor:
    """A [1, 4, 4] float64 c2w with rotation columns (right, up, back)."""
    c2w = torch.eye(4, dtype=torch.float64)
    if rot is not None:
        c2w[:3, :3] = rot
    c2w[:3, 3] = torch.tensor(eye, dtype=torch.float64)
    return c2w[None]


def test_scene_constants() -> None:
    assert synthetic.ROOM_MIN == (-2.0, 0.0, -1.5)
    assert synthetic.ROOM_MAX == (2.0, 2.5, 1.5)
    assert synthetic.SURFACES[:6] == (
        "floor",
        "ceiling",
        "wall_west",
        "wall_east",
        "wall_north",
        "wall_south",
    )
    assert len(synthetic.SURFACES) == 11


def test_default_intrinsics() -> None:
    k = synthetic.default_intrinsics()
    assert (k.width, k.height) == (160, 120)
    assert (k.cx, k.cy) == (80.0, 60.0)
    assert k.fx == pytest.approx(80.0 / math.tan(math.radians(30.0)), rel=1e-12)
    assert k.fy == k.fx
    assert synthetic.default_intrinsics(320, 240, 90.0).fx == pytest.approx(160.0, rel=1e-12)


def test_render_shapes_and_dtypes() -> None:
    c2w = torch.cat([pose((0.0, 1.25, 0.0)), pose((0.3, 1.0, -0.2))]).float()
    rgb, depth = synthetic.render(c2w[:, :3, :])  # [B, 3, 4] float32, default intrinsics
    assert rgb.shape == (2, 120, 160, 3) and rgb.dtype == torch.float32
    assert depth.shape == (2, 120, 160) and depth.dtype == torch.float32
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    assert bool((depth > 0).all()) and bool(torch.isfinite(depth).all())
    rgb4, depth4 = synthetic.render(c2w.double(), synthetic.default_intrinsics())
    assert torch.allclose(rgb4, rgb) and torch.allclose(depth4, depth, atol=1e-5)
    # z-depth never exceeds the Euclidean distance.
    _, z = synthetic.render(c2w, depth="z")
    assert bool((z <= depth + 1e-6).all())


def test_centre_depth_facing_a_wall_is_the_analytic_distance() -> None:
    eye = (0.1, 1.3, 0.1)
    # Identity rotation: looking along -z at the north wall z = -1.5, 1.6 m away.
    _, depth = synthetic.render(pose(eye), ODD)
    _, z = synthetic.render(pose(eye), ODD, depth="z")
    assert depth[0, 60, 80].item() == pytest.approx(1.6, abs=1e-6)
    # Head-on: every pixel on that wall has z-depth 1.6, Euclidean depth 1.6 |d_cam|.
    for i, j in [(50, 70), (70, 95)]:
        d_cam = torch.tensor([(j + 0.5 - ODD.cx) / ODD.fx, -(i + 0.5 - ODD.cy) / ODD.fy, -1.0])
        assert z[0, i, j].item() == pytest.approx(1.6, abs=1e-5)
        assert depth[0, i, j].item() == pytest.approx(1.6 * d_cam.norm().item(), abs=1e-5)
    # Turned to face the east wall x = 2 (camera -z along world +x): 1.9 m.
    rot = torch.tensor([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    _, depth = synthetic.render(pose(eye, rot), ODD)
    assert depth[0, 60, 80].item() == pytest.approx(1.9, abs=1e-6)


def test_render_is_deterministic_and_keeps_the_device_and_graph_free() -> None:
    c2w = pose((0.2, 1.2, 0.3)).requires_grad_(True)
    a = synthetic.render(c2w)
    b = synthetic.render(c2w)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert a[0].device == c2w.device and not a[0].requires_grad


def test_generation_is_deterministic_per_seed_and_the_test_path_is_separate() -> None:
    a = synthetic.generate(seed=1, frames_per_sequence=30)
    b = synthetic.generate(seed=1, frames_per_sequence=30)
    c = synthetic.generate(seed=2, frames_per_sequence=30)
    assert torch.equal(a.train_c2w, b.train_c2w) and torch.equal(a.test_c2w, b.test_c2w)
    assert a.train_names == b.train_names == c.train_names
    assert (a.train_c2w - c.train_c2w).abs().amax(dim=(1, 2)).min() > 1e-6
    assert a.train_c2w.shape == (90, 4, 4) and a.train_c2w.dtype == torch.float64
    assert a.test_c2w.shape == (30, 4, 4)
    assert a.train_sequences == ["seq-01", "seq-02", "seq-03"]
    assert a.test_sequences == ["seq-04"]
    assert a.root is None
    assert a.train_image_paths[0] == Path("seq-01/frame-000000.color.png")
    # No test camera coincides with a training camera.
    dist = torch.cdist(a.test_c2w[:, :3, 3], a.train_c2w[:, :3, 3])
    rel = a.test_c2w[:, None, :3, :3].transpose(-1, -2) @ a.train_c2w[None, :, :3, :3]
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angle_deg = torch.rad2deg(torch.arccos(cos))
    assert (dist + 0.01 * angle_deg).min() > 0.02
    # Rigid poses with bottom row [0, 0, 0, 1].
    r = a.train_c2w[:, :3, :3]
    assert torch.allclose(r.transpose(1, 2) @ r, torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert torch.equal(a.train_c2w[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(90, 4).double())


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk."""
    data = path.read_bytes()[:32]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    w, h, depth, colour = struct.unpack(">IIBB", data[16:26])
    return w, h, depth, colour


def test_write_dataset_layout(tmp_path: Path) -> None:
    root = tmp_path / "synthetic"
    ds = synthetic.write_dataset(
        root, seed=3, width=32, height=24, train_sequences=2, frames_per_sequence=3
    )
    assert ds.root == root
    assert (root / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
    assert (root / "TestSplit.txt").read_text() == "sequence3\n"
    meta = json.loads((root / "scene.json").read_text())
    assert (meta["width"], meta["height"], meta["cx"], meta["cy"]) == (32, 24, 16.0, 12.0)
    assert meta["fx"] == pytest.approx(ds.intrinsics.fx)
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    kinds = ("color.png", "depth.png", "pose.txt")
    frames = [f"seq-{s:02d}/frame-{i:06d}.{k}" for s in (1, 2, 3) for i in range(3) for k in kinds]
    want = sorted(frames + ["TrainSplit.txt", "TestSplit.txt", "scene.json"])
    assert files == want
    assert ds.train_names == [f"seq-{s:02d}/frame-{i:06d}" for s in (1, 2) for i in range(3)]
    assert ds.test_image_paths[1] == root / "seq-03/frame-000001.color.png"
    assert png_header(ds.test_image_paths[1]) == (32, 24, 8, 2)  # 8-bit RGB
    assert png_header(root / "seq-03/frame-000001.depth.png") == (32, 24, 16, 0)  # 16-bit grey
    # Pose files: 4x4 c2w with OpenCV camera axes (y and z of the camera flipped).
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    for name, c2w in zip(ds.train_names + ds.test_names, torch.cat([ds.train_c2w, ds.test_c2w])):
        text = (root / f"{name}.pose.txt").read_text()
        cv = torch.tensor([float(v) for v in text.split()], dtype=torch.float64).view(4, 4)
        assert torch.allclose(cv, c2w @ flip, atol=1e-11), name
    # Same seed, same poses as generate().
    gen = synthetic.generate(seed=3, width=32, height=24, train_sequences=2, frames_per_sequence=3)
    assert torch.equal(gen.train_c2w, ds.train_c2w)


def test_bad_input() -> None:
    with pytest.raises(pmrs.ShapeError) as e:
        synthetic.render(torch.zeros(2, 3, 3))
    assert str(e.value).startswith("c2w:")
    with pytest.raises(pmrs.ShapeError) as e:
        synthetic.render(torch.zeros(3, 4))
    assert str(e.value).startswith("c2w:")
    with pytest.raises(pmrs.ArgumentTypeError):
        synthetic.render([[1.0]])  # type: ignore[arg-type]
    with pytest.raises(pmrs.DTypeError):
        synthetic.render(torch.zeros(1, 3, 4, dtype=torch.int64))
    bad = pose((0.0, 1.0, 0.0))
    bad[0, 0, 3] = float("nan")
    with pytest.raises(pmrs.InvalidValueError) as e:
        synthetic.render(bad)
    assert str(e.value).startswith("c2w:")
    with pytest.raises(pmrs.InvalidValueError) as e:
        synthetic.render(pose((0.0, 1.0, 0.0)), depth="range")  # type: ignore[arg-type]
    assert str(e.value).startswith("depth:")
    for kwargs, arg in [
        ({"train_sequences": 0}, "train_sequences:"),
        ({"test_sequences": -1}, "test_sequences:"),
        ({"frames_per_sequence": 0}, "frames_per_sequence:"),
        ({"jitter_m": 1.0}, "jitter_m:"),
        ({"fov_x_deg": 0.0}, "fov_x_deg:"),
        ({"width": 0}, "width:"),
    ]:
        with pytest.raises(pmrs.InvalidValueError) as e:
            synthetic.generate(**kwargs)  # type: ignore[arg-type]
        assert str(e.value).startswith(arg), (kwargs, str(e.value))
