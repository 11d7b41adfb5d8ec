"""The bad-input table: curated hostile inputs, each a named error of the pmrs hierarchy whose
message names the culprit (argument, file, frame or value). One row per case; the fuzzer
(``tests/fuzz.py``) covers the parsers' random inputs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import fuzz
import pmrs
from pmrs import camera, data, metrics, retrieval, sampling, se3
from pmrs.errors import (ArgumentTypeError, CheckpointError, ConfigError, DatasetError,
                         DTypeError, InvalidValueError, PmError, PmFileNotFoundError, ShapeError,
                         UnsupportedError)
from pmrs.nerf import checkpoint as ckpt
from pmrs import config

EYE = torch.eye(4)[None]
K = camera.Intrinsics(10.0, 10.0, 5.0, 4.0, 10, 8)


def _transforms(tmp: Path, **meta) -> Path:
    """A transforms.json scene whose camera block is ``meta`` (else fuzz's seed's)."""
    root = tmp / "scene"
    fuzz.seed_transforms(root)
    for name in ("transforms_train.json", "transforms_val.json"):
        d = json.loads((root / name).read_text())
        if meta:
            for key in ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2"):
                d.pop(key, None)
            d.update(meta)
        (root / name).write_text(json.dumps(d))
    return root


def _edit_frames(root: Path, edit) -> Path:
    p = root / "transforms_train.json"
    d = json.loads(p.read_text())
    edit(d["frames"])
    p.write_text(json.dumps(d))
    return root


def _load(root: Path, **kw):
    return data.load_scene("transforms", root, world_dir=root / "w", **kw)


def _touch(scene) -> None:
    for i in range(len(scene.train)):
        scene.train[i]["image"]


def _fused_double_backward():
    s = torch.rand(4, 6, requires_grad=True)
    out = pmrs.composite(s, torch.full((4, 6), 0.1), torch.rand(4, 6, 3), backend="fused")
    torch.autograd.grad(out.values.sum(), s, create_graph=True)


def _truncated_png(tmp: Path) -> None:
    root = _transforms(tmp)
    img = root / "images" / "001.png"
    img.write_bytes(img.read_bytes()[:60])
    _touch(_load(root))


def _mixed_sizes(tmp: Path) -> None:
    root = _transforms(tmp, camera_angle_x=0.8)
    fuzz._png(root / "images" / "002.png", 12, 16)
    _load(root)


def _outlier_camera(tmp: Path) -> None:
    root = _transforms(tmp)
    p = root / "transforms_train.json"
    d = json.loads(p.read_text())
    for i in range(3):
        d["frames"].append(dict(d["frames"][i]))
    d["frames"][4] = {**d["frames"][4], "transform_matrix": [row[:3] + [1e200 if j == 0 else row[3]]
                                                             for j, row in enumerate(
                                                                 d["frames"][4]["transform_matrix"])]}
    p.write_text(json.dumps(d))
    _load(root)


def _colmap_k1(tmp: Path) -> None:
    root = tmp / "colmap"
    fuzz.seed_colmap_text(root)
    cams = root / "sparse" / "cameras.txt"
    cams.write_text(cams.read_text().replace("-0.02", "1e200"))
    data.load_scene("colmap", root, world=False)


def _config_file(tmp: Path, text: str) -> None:
    p = tmp / "c.toml"
    p.write_text(text)
    config.load_config(p)


def _garbage_checkpoint(tmp: Path) -> None:
    p = tmp / "x.safetensors"
    p.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    ckpt.read_tensors(p)


def _foreign_safetensors(tmp: Path) -> None:
    from safetensors.torch import save_file

    p = tmp / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(p))
    ckpt.read_state(p)


def _checkpoint_without_apr(tmp: Path) -> None:
    p = tmp / "apr.safetensors"
    ckpt.save_checkpoint(p, {"w": torch.zeros(2)}, state={"step": 1})
    pmrs.Localizer.load(p)


def _pose_file(tmp: Path, data: bytes) -> None:
    (tmp / "poses.txt").write_bytes(data)
    pmrs.refine.read_pose_file(tmp / "poses.txt")


def _refine_with(c2w=None, **options):
    from test_refine import HIST, K as K_REFINE, S, _model, _pose

    pmrs.refine.refine(_model(), torch.zeros(1, 18, 24, 3), K_REFINE,
                       _pose() if c2w is None else c2w, S, histograms=HIST, **options)


# (id, function of tmp_path, exception class, words the message must contain)
CASES = [
    # Sizes checked before any allocation.
    ("random_rays_2^40", lambda t: camera.random_rays(EYE, K, n=2**40, seed=0),
     InvalidValueError, ["n"]),
    ("intrinsics_width_2^62", lambda t: camera.Intrinsics(100, 100, 50, 50, 2**62, 4),
     InvalidValueError, ["width"]),
    ("stratified_2^40", lambda t: sampling.stratified(torch.zeros(4), torch.ones(4), 2**40, seed=1),
     InvalidValueError, ["n"]),
    ("random_rays_negative_n", lambda t: camera.random_rays(EYE, K, n=-3, seed=0),
     InvalidValueError, ["n", "-3"]),
    ("random_rays_float_n", lambda t: camera.random_rays(EYE, K, n=2.5, seed=0),
     ArgumentTypeError, ["n", "float"]),
    # Nonsense values.
    ("stratified_near_above_far",
     lambda t: sampling.stratified(torch.ones(4), torch.zeros(4), 8, seed=1),
     InvalidValueError, ["far"]),
    ("importance_nan_weights",
     lambda t: sampling.importance(torch.linspace(0, 1, 9).expand(2, 9),
                                   torch.full((2, 9), float("nan")), 4, seed=0),
     InvalidValueError, ["weights", "NaN"]),
    ("matrix_to_quat_nan", lambda t: se3.matrix_to_quat(torch.full((1, 3, 3), float("nan"))),
     InvalidValueError, ["rot", "NaN"]),
    ("se3_exp_1e30", lambda t: se3.se3_exp(torch.full((1, 6), 1e30)),
     InvalidValueError, ["twist", "rad"]),
    ("se3_exp_inf", lambda t: se3.se3_exp(torch.tensor([[0.0, 0, 0, math.inf, 0, 0]])),
     InvalidValueError, ["twist", "NaN or inf"]),
    ("axis_angle_degrees_as_radians",
     lambda t: se3.axis_angle_to_matrix(torch.tensor([[0.0, 36000.0, 0.0]])),
     InvalidValueError, ["axis_angle", "exceeds"]),
    ("image_rays_zero_c2w", lambda t: camera.image_rays(torch.zeros(1, 4, 4), K),
     InvalidValueError, ["c2w"]),
    ("intrinsics_negative_focal", lambda t: camera.Intrinsics(-10, 10, 5, 4, 10, 8),
     InvalidValueError, ["fx"]),
    ("image_rays_unbatched", lambda t: camera.image_rays(torch.eye(4), K),
     ShapeError, ["c2w"]),
    # Compositing.
    ("composite_shape_mismatch",
     lambda t: pmrs.composite(torch.rand(4, 6), torch.rand(6, 4), torch.rand(4, 6, 3)),
     ShapeError, ["deltas"]),
    ("composite_mixed_dtypes",
     lambda t: pmrs.composite(torch.rand(4, 6), torch.rand(4, 6).double(), torch.rand(4, 6, 3)),
     DTypeError, ["deltas"]),
    ("composite_negative_density",
     lambda t: pmrs.composite(-torch.ones(4, 6), torch.rand(4, 6), torch.rand(4, 6, 3)),
     InvalidValueError, ["sigma"]),
    ("composite_fused_double_backward", lambda t: _fused_double_backward(),
     UnsupportedError, ['backend="torch"']),
    # Datasets.
    ("scene_missing", lambda t: data.load_scene("transforms", t / "nowhere"),
     PmFileNotFoundError, ["nowhere"]),
    ("scene_unknown_kind", lambda t: data.load_scene("llff", _transforms(t)),
     InvalidValueError, ["kind", "llff"]),
    ("scene_negative_downsample", lambda t: _load(_transforms(t), downsample=-2),
     InvalidValueError, ["downsample"]),
    ("scene_string_downsample", lambda t: _load(_transforms(t), downsample="2"),
     ArgumentTypeError, ["downsample"]),
    ("scene_bad_eval_split", lambda t: _load(_transforms(t), eval_split="dev"),
     InvalidValueError, ["eval_split", "dev"]),
    ("camera_angle_y_near_pi", lambda t: _load(_transforms(t, camera_angle_x=0.8,
                                                           camera_angle_y=3.14159)),
     DatasetError, ["transforms_train.json", "frames[0]", "field of view in y"]),
    ("camera_angle_y_negative", lambda t: _load(_transforms(t, camera_angle_x=0.8,
                                                            camera_angle_y=-0.1)),
     DatasetError, ["transforms_train.json", "frames[0]", "camera_angle_y"]),
    ("camera_angle_x_zero", lambda t: _load(_transforms(t, camera_angle_x=0.0)),
     DatasetError, ["transforms_train.json", "frames[0]"]),
    ("fl_x_1e-300", lambda t: _load(_transforms(t, fl_x=1e-300, w=16, h=12)),
     DatasetError, ["frames[0]", "field of view in x"]),
    ("fl_x_1e300", lambda t: _load(_transforms(t, fl_x=1e300, w=16, h=12)),
     DatasetError, ["frames[0]", "field of view in x"]),
    ("k1_1e10", lambda t: _load(_transforms(t, fl_x=14.0, w=16, h=12, k1=1e10)),
     DatasetError, ["frames[0]", "k1"]),
    ("principal_point_outside", lambda t: _load(_transforms(t, fl_x=14.0, cx=-40.0, w=16, h=12)),
     DatasetError, ["frames[0]", "cx"]),
    ("colmap_opencv_k1_1e200", lambda t: _colmap_k1(t), DatasetError, ["cameras.txt", "k1"]),
    ("frame_without_file_path",
     lambda t: _load(_edit_frames(_transforms(t), lambda f: f[1].pop("file_path"))),
     DatasetError, ["frames[1]", "file_path"]),
    ("frame_not_a_rotation",
     lambda t: _load(_edit_frames(_transforms(t), lambda f: f[0]["transform_matrix"][0]
                                  .__setitem__(0, 3.0))),
     DatasetError, ["frames[0]", "not a rotation"]),
    ("frame_image_missing",
     lambda t: _load(_edit_frames(_transforms(t), lambda f: f[2].__setitem__("file_path",
                                                                            "images/gone.png"))),
     PmFileNotFoundError, ["gone.png"]),
    ("truncated_png", _truncated_png, DatasetError, ["001.png"]),
    ("mixed_image_sizes", _mixed_sizes, DatasetError, ["002", "12x16", "16x12"]),
    ("camera_at_1e200", _outlier_camera, InvalidValueError, ["training frame", "corrupt pose"]),
    ("split_unlabelled_negative_seed",
     lambda t: data.split_unlabelled(_load(_transforms(t)).test, 0.5, seed=-1),
     InvalidValueError, ["seed"]),
    ("split_unlabelled_fraction_one",
     lambda t: data.split_unlabelled(_load(_transforms(t)).test, 1.0),
     InvalidValueError, ["fraction"]),
    # Configuration.
    ("config_unknown_key", lambda t: _config_file(t, "[stage1]\nstepz = 3\n"),
     ConfigError, ["stage1.stepz"]),
    ("config_wrong_type", lambda t: _config_file(t, "[stage1]\nsteps = \"many\"\n"),
     ConfigError, ["stage1.steps", "many"]),
    ("config_not_toml", lambda t: _config_file(t, "[stage1\nsteps = 3\n"),
     ConfigError, ["c.toml"]),
    ("config_missing", lambda t: config.load_config(t / "none.toml"),
     PmFileNotFoundError, ["none.toml"]),
    ("config_bad_override", lambda t: config.load_config(overrides=["stage1.steps"]),
     ConfigError, ["stage1.steps"]),
    # Checkpoints.
    ("checkpoint_garbage", _garbage_checkpoint, CheckpointError, ["x.safetensors"]),
    ("checkpoint_missing", lambda t: ckpt.read_tensors(t / "none.safetensors"),
     PmFileNotFoundError, ["none.safetensors"]),
    ("checkpoint_foreign_safetensors", _foreign_safetensors, CheckpointError,
     ["foreign.safetensors"]),
    ("localizer_checkpoint_without_apr", _checkpoint_without_apr, CheckpointError,
     ["apr.safetensors"]),
    # Metrics, retrieval, refinement settings.
    ("pose_errors_shape_mismatch",
     lambda t: metrics.pose_errors(torch.eye(4)[None].expand(3, 4, 4), torch.eye(4)[None]),
     ShapeError, ["gt"]),
    ("sample_pdf_2^40",
     lambda t: sampling.sample_pdf(torch.linspace(0, 1, 9).expand(2, 9), torch.rand(2, 8), 2**40,
                                   seed=0),
     InvalidValueError, ["n"]),
    ("thumbnails_size_2^31",
     lambda t: retrieval.thumbnail_descriptors(torch.rand(2, 8, 8, 3), 2**31),
     InvalidValueError, ["size"]),
    ("pose_file_not_utf8", lambda t: _pose_file(t, b"frame 1 0 0 0 0 0 0\xff\n"),
     DatasetError, ["poses.txt", "UTF-8"]),
    ("pose_file_zero_quaternion", lambda t: _pose_file(t, b"frame 0 0 0 0 1 2 3\n"),
     DatasetError, ["poses.txt:1", "zero"]),
    ("refine_not_a_rotation",
     lambda t: _refine_with(c2w=torch.eye(4)[:3][None] * 2.0),
     InvalidValueError, ["c2w"]),
    ("thumbnails_size_zero", lambda t: retrieval.thumbnail_descriptors(torch.rand(2, 8, 8, 3), 0),
     InvalidValueError, ["size"]),
    ("refine_coarse_fraction_one",
     lambda t: _refine_with(coarse_fraction=1.0),
     PmError, ["coarse_fraction"]),
    ("refine_jacobian_unknown",
     lambda t: _refine_with(jacobian="secant"),
     PmError, ["jacobian", "image", "differences"]),
]


def test_the_table_is_large_enough():
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, tmp_path):
    name, run, exc, words = case
    with pytest.raises(PmError) as info:
        run(tmp_path)
    assert isinstance(info.value, exc), f"{name}: {type(info.value).__name__}: {info.value}"
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{name}: {w!r} not in {msg!r}"
