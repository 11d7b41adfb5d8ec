"""pm-eval, the standalone evaluation binary (crates/pm-apr/src/bin/pm-eval.rs): on a tiny APR
trained in seconds, its per-frame errors and medians equal those computed in Python
(pmrs.apr.train.predict, Scene.to_dataset, pmrs.metrics.pose_errors); its files follow the
documented layout; bad input gives a clear message and a non-zero exit."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import pmrs
from pmrs import data as pm_data
from pmrs import metrics as pm_metrics
from pmrs.apr import train as T
from pmrs.nerf import checkpoint as ckpt
from pmrs import config as cfgmod

BINARY = Path(__file__).resolve().parents[1] / "target" / "release" / "pm-eval"


@pytest.fixture(scope="module")
def binary() -> Path:
    if not BINARY.is_file():
        pytest.skip(f"{BINARY} is not built (run `make build`)")
    return BINARY


def run(binary: Path, *args, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _tiny_config(base: Path, width: int = 64, height: int = 48):
    """A small built-in scene written into ``base`` and the configuration of a tiny NeRF (2 + 2
    steps) and APR (pose loss alone, 3 steps) on it."""
    root = base / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=width, height=height, train_sequences=2,
                                 test_sequences=1, frames_per_sequence=12)
    return cfgmod.load_config(preset="quick", overrides=[
        f"data.root={root}", f"run_dir={base / 'run'}", "data.downsample=1",
        "data.max_eval_images=1", "model.width=16", "model.depth=2", "model.skip=1",
        "model.pos_freqs=3", "model.pose_feature_dim=8", "render.n_coarse=8",
        "render.n_fine=4", "stage1.steps=2", "stage1.batch_rays=64", "stage1.eval_every=2",
        "stage2.steps=2", "stage2.eval_every=2", "apr.steps=3", "apr.batch_size=4",
        "apr.lr=1e-5", "apr.experiment=1", "apr.w_image=0", "apr.rvs_batch=0",
        "apr.feature_dim=8", "apr.feature_stride=4", "apr.eval_every=3",
        "apr.checkpoint_every=3", "apr.val_stride=6", "apr.unlabelled_fraction=0",
        "device=cpu"])


@pytest.fixture(scope="module")
def apr_run(tmp_path_factory):
    """A tiny NeRF (2 + 2 steps) and an APR trained on the pose loss alone (3 steps) on a small
    built-in scene (64x48): the checkpoint is what matters, not its accuracy."""
    from pmrs.nerf.train import train

    base = tmp_path_factory.mktemp("pm_eval")
    cfg = _tiny_config(base)
    train(cfg, progress=False)
    summary = T.train_apr(cfg, progress=False)
    path = Path(cfg.run_dir) / cfg.apr.run_name / "best.safetensors"
    assert path.is_file()
    return cfg, summary["model"], path


@pytest.fixture(scope="module")
def evaluated(apr_run, binary, tmp_path_factory):
    cfg, model, path = apr_run
    out = tmp_path_factory.mktemp("pm_eval_out")
    r = run(binary, "--checkpoint", path, "--json", out / "r.json", "--poses", out / "p.txt",
            "--thresholds", "0.25,2", "--thresholds", "1,30", "--batch", 4)
    assert r.returncode == 0, r.stderr
    return r, json.loads((out / "r.json").read_text()), (out / "p.txt").read_text()


def python_errors(cfg, model):
    """The test split's errors computed in Python, as the trainer's `evaluate` does but over
    the whole split and in dataset units through Scene.to_dataset."""
    d = cfg.data
    scene = pm_data.load_scene("7scenes", d.root, downsample=d.downsample, world=True,
                               world_dir=cfg.run_dir, train_every=1, test_every=1)
    images = T._u8(scene.test.images(list(range(len(scene.test)))))
    pred = T.predict(model, images, batch=4)                  # [N, 3, 4], NeRF world
    pred_ds = scene.to_dataset(pred)                           # [N, 4, 4], dataset units
    gt = scene.test.poses(world=False)
    t_err, r_err = pm_metrics.pose_errors(pred_ds, gt)
    return scene, pred_ds, t_err, r_err


def test_errors_match_python(apr_run, evaluated):
    cfg, model, path = apr_run
    r, report, _ = evaluated
    scene, pred_ds, t_err, r_err = python_errors(cfg, model)
    state = ckpt.read_state(path)
    torch.testing.assert_close(torch.tensor(scene.world["average_c2w"], dtype=torch.float64),
                               torch.tensor(state["world"]["average_c2w"], dtype=torch.float64))
    frames = report["frames"]
    assert [f["name"] for f in frames] == list(scene.test.names)
    t_bin = torch.tensor([f["t_err_m"] for f in frames], dtype=torch.float64)
    r_bin = torch.tensor([f["r_err_deg"] for f in frames], dtype=torch.float64)
    torch.testing.assert_close(t_bin, t_err, atol=1e-4, rtol=0)
    torch.testing.assert_close(r_bin, r_err, atol=1e-3, rtol=0)
    c2w = torch.tensor([f["pred_c2w"] for f in frames], dtype=torch.float64)
    torch.testing.assert_close(c2w, pred_ds[:, :3, :4], atol=1e-4, rtol=0)
    s = report["summary"]
    assert s["n"] == len(scene.test) == report["data"]["n_frames"]
    want = pm_metrics.summarize(t_err, r_err)
    assert s["median_t_err_m"] == pytest.approx(want.median_t_err_m, abs=1e-4)
    assert s["median_r_err_deg"] == pytest.approx(want.median_r_err_deg, abs=1e-3)
    assert s["mean_t_err_m"] == pytest.approx(want.mean_t_err_m, abs=1e-4)
    assert s["mean_r_err_deg"] == pytest.approx(want.mean_r_err_deg, abs=1e-3)
    # Recalls: the three defaults, then the extra thresholds, in order.
    keys = [x["key"] for x in s["recalls"]]
    assert keys == ["5cm_5deg", "2cm_2deg", "10cm_5deg", "25cm_2deg", "100cm_30deg"]
    for x in s["recalls"]:
        n = int(((t_bin <= x["t_m"]) & (r_bin <= x["r_deg"])).sum())
        assert x["count"] == n and x["fraction"] == pytest.approx(n / s["n"])


def test_report_layout(apr_run, evaluated):
    cfg, _, path = apr_run
    r, report, _ = evaluated
    assert set(report) == {"tool", "version", "checkpoint", "data", "summary", "outliers",
                           "timing", "frames"}
    ck = report["checkpoint"]
    assert ck["format"] == "pmrs-apr-1" and ck["image_size"] == [64, 48]
    assert (ck["feature_dim"], ck["feature_stride"], ck["adapt_hidden"]) == (8, 4, 64)
    d = report["data"]
    assert d["scene"] == "dataset" and d["kind"] == "synthetic" and d["split"] == "test"
    t = report["timing"]
    assert t["images"] == d["n_frames"] and (t["width"], t["height"]) == (64, 48)
    assert t["images_per_s"] > 0 and t["ms_per_image"] > 0 and t["decode_s"] >= 0
    assert t["batch"] == 4 and t["device"] == "cpu"
    o = report["outliers"]
    n = min(30, d["n_frames"])
    assert len(o["indices"]) == len(o["names"]) == len(o["distance_m"]) == n
    errs = [report["frames"][i]["t_err_m"] for i in o["indices"]]
    assert o["mean_t_err_m"] == pytest.approx(sum(errs) / n)
    assert o["distance_m"] == sorted(o["distance_m"], reverse=True)
    # The table: the scene, recalls, timing and the outlier table.
    assert "scene dataset" in r.stdout and "recall 25cm_2deg" in r.stdout
    assert "images/s" in r.stdout and "outliers" in r.stdout


def test_pose_file(evaluated):
    _, report, text = evaluated
    lines = text.splitlines()
    assert lines[0].startswith("#")
    for word in ("qw qx qy qz tx ty tz t_err_m r_err_deg", "wxyz", "OpenGL", "camera-to-world"):
        assert word in lines[0]
    rows = [line.split() for line in lines[1:]]
    assert len(rows) == len(report["frames"])
    for row, f in zip(rows, report["frames"]):
        assert len(row) == 10 and row[0] == f["name"]
        q = torch.tensor([float(v) for v in row[1:5]], dtype=torch.float64)
        assert q[0] >= 0 and float(q.norm()) == pytest.approx(1.0, abs=1e-9)
        rot = pmrs.se3.quat_to_matrix(q[None])[0]
        torch.testing.assert_close(rot, torch.tensor(f["pred_c2w"], dtype=torch.float64)[:, :3],
                                   atol=1e-9, rtol=0)
        assert [float(v) for v in row[5:8]] == pytest.approx([r[3] for r in f["pred_c2w"]])
        assert float(row[8]) == pytest.approx(f["t_err_m"]) and float(row[9]) == pytest.approx(
            f["r_err_deg"])
    assert all(math.isfinite(float(v)) for row in rows for v in row[1:])


def test_bad_input(apr_run, binary, tmp_path):
    cfg, _, path = apr_run
    missing = tmp_path / "missing.safetensors"
    r = run(binary, "--checkpoint", missing, "--quiet")
    assert r.returncode == 2 and str(missing) in r.stderr and "pm-eval: error" in r.stderr
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!" + bytes(range(40)))
    r = run(binary, "--checkpoint", garbage)
    assert r.returncode == 2 and str(garbage) in r.stderr
    # A NeRF checkpoint is not an APR checkpoint.
    nerf = ckpt.latest_checkpoint(cfg.run_dir)
    r = run(binary, "--checkpoint", nerf)
    assert r.returncode == 2 and "not an APR checkpoint" in r.stderr and str(nerf) in r.stderr
    nodata = tmp_path / "no-such-scene"
    r = run(binary, "--checkpoint", path, "--data", nodata)
    assert r.returncode == 2 and str(nodata) in r.stderr
    # Another resolution than the network's: a clear message, no crash.
    r = run(binary, "--checkpoint", path, "--downsample", 2)
    assert r.returncode == 2 and "image size mismatch" in r.stderr and "64x48" in r.stderr
    # Usage errors keep clap's status.
    r = run(binary, "--checkpoint", path, "--thresholds", "nope")
    assert r.returncode == 2 and "thresholds" in r.stderr
    r = run(binary)
    assert r.returncode == 2 and "--checkpoint" in r.stderr


def test_retrieval_baseline(apr_run, binary, tmp_path):
    """--retrieval scores the nearest-training-image baseline beside the APR; it matches
    pmrs.retrieval on the same images (8-bit, as the trainer keeps them)."""
    from pmrs import retrieval as R

    cfg, _, path = apr_run
    r = run(binary, "--checkpoint", path, "--retrieval", "--json", tmp_path / "r.json",
            "--thresholds", "0.25,2")
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    rt = report["retrieval"]
    n = report["data"]["n_frames"]
    assert rt["size"] == 32 and rt["n_database"] == report["data"]["n_train"]
    s = rt["summary"]
    assert s["n"] == n and len(rt["frames"]) == n
    for key in ("median_t_err_m", "median_r_err_deg", "mean_t_err_m", "mean_r_err_deg"):
        assert math.isfinite(s[key]) and s[key] >= 0, key
    assert [x["key"] for x in s["recalls"]] == [x["key"] for x in report["summary"]["recalls"]]
    assert all(-1.0 <= f["score"] <= 1.0 + 1e-6 for f in rt["frames"])
    assert "retrieval (NN of" in r.stdout and "| " in r.stdout
    # The same baseline in Python.
    d = cfg.data
    scene = pm_data.load_scene("7scenes", d.root, downsample=d.downsample, world=False,
                               train_every=1, test_every=1)
    train = T._u8(scene.train.images(list(range(len(scene.train)))))
    test = T._u8(scene.test.images(list(range(len(scene.test)))))
    _, idx, _ = R.RetrievalIndex(train, scene.train.poses(world=False)).localize(test)
    assert [f["train_index"] for f in rt["frames"]] == idx.tolist()
    assert [f["train_name"] for f in rt["frames"]] == [scene.train.names[i] for i in idx]
    want = R.retrieval_errors(train, scene.train.poses(world=False), test,
                              scene.test.poses(world=False))
    assert s["median_t_err_m"] == pytest.approx(want["median_t_err_m"], abs=1e-9)
    assert s["median_r_err_deg"] == pytest.approx(want["median_r_err_deg"], abs=1e-6)


def _localizer_refines_as_refine(cfg, path: Path, loc):
    """``loc.localize_batch(..., refine=2)`` on two test frames at the dataset's resolution
    equals :func:`pmrs.refine.refine` on the run's NeRF-P from the Localizer's own predictions,
    mapped to the dataset frame. Returns the refined poses and the images."""
    from pmrs.refine import load_nerf_beside, refine

    d = cfg.data
    scene = pm_data.load_scene("7scenes", d.root, downsample=d.downsample, world=True,
                               world_dir=cfg.run_dir, train_every=1, test_every=1)
    images = T._u8(scene.test.images([0, 1]))
    poses = loc.localize_batch(images, refine=2)
    model, settings = load_nerf_beside(path)
    init = scene.to_nerf(torch.stack([p.c2w for p in loc.localize_batch(images)])).float()
    want = scene.to_dataset(refine(model, images, scene.test.intrinsics(0), init[:, :3],
                                   settings, iterations=2).c2w.double())
    for p, w in zip(poses, want):
        assert torch.allclose(p.c2w, w, atol=1e-3)
    return poses, images


def test_refine_paths_agree(apr_run, binary, tmp_path):
    """Test-time refinement where users meet it: `pm-eval --refine N` (table, JSON, refined
    pose file), `pmrs refine` on a pose file and `Localizer(..., refine=N)` run the same Rust
    code on the run's NeRF-P (which the APR checkpoint records) and give the same poses."""
    from pmrs.cli import main as cli_main
    from pmrs.refine import read_pose_file

    cfg, _, path = apr_run
    state = ckpt.read_state(path)
    assert state["nerf"]["checkpoint"].startswith("../checkpoints/step-")
    assert {"near", "far", "n_coarse", "n_fine"} <= set(state["nerf"]["render"])
    plain = tmp_path / "plain.txt"
    r = run(binary, "--checkpoint", path, "--poses", plain, "--quiet")
    assert r.returncode == 0, r.stderr
    r = run(binary, "--checkpoint", path, "--refine", 2, "--json", tmp_path / "r.json",
            "--poses", tmp_path / "refined.txt", timeout=300)
    assert r.returncode == 0, r.stderr
    assert "refined median t / r" in r.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    ref = rep["refined"]
    n = rep["data"]["n_frames"]
    assert ref["iterations"] == 2 and len(ref["frames"]) == n and ref["summary"]["n"] == n
    assert ref["jacobian"] == "image"
    assert 0.0 <= ref["converged_fraction"] <= 1.0
    # The CLI on pm-eval's (unrefined) pose file gives the same refined poses.
    out = tmp_path / "cli.txt"
    assert cli_main(["refine", str(path), str(plain), str(out), "--iterations", "2"]) == 0
    a = dict(read_pose_file(tmp_path / "refined.txt"))
    b = dict(read_pose_file(out))
    assert a.keys() == b.keys() and len(a) == n
    for name in a:
        assert torch.allclose(a[name], b[name], atol=2e-4), name
    # --jacobian picks the other Jacobian: other poses from the same start.
    out_fd = tmp_path / "cli_fd.txt"
    assert cli_main(["refine", str(path), str(plain), str(out_fd), "--iterations", "2",
                     "--jacobian", "differences"]) == 0
    c = dict(read_pose_file(out_fd))
    assert c.keys() == a.keys() and any(not torch.equal(c[k], b[k]) for k in c)
    # ... as pm-eval's --refine-jacobian does.
    r = run(binary, "--checkpoint", path, "--refine", 2, "--refine-jacobian", "differences",
            "--poses", tmp_path / "refined_fd.txt", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    d = dict(read_pose_file(tmp_path / "refined_fd.txt"))
    for name in c:
        assert torch.allclose(c[name], d[name], atol=2e-4), name
    r = run(binary, "--checkpoint", path, "--refine", 1, "--refine-jacobian", "secant")
    assert r.returncode == 2 and "refine-jacobian" in r.stderr and "secant" in r.stderr, r.stderr
    # The Localizer refines its own predictions with the same code: as pmrs.refine.refine on
    # the run's NeRF-P, mapped to the dataset frame.
    loc = pmrs.Localizer.load(path)
    poses, images = _localizer_refines_as_refine(cfg, path, loc)
    assert all(p.converged is not None for p in poses)
    assert loc.localize_batch(images)[0].converged is None
    with pytest.raises(pmrs.ConfigError, match="refine"):
        loc.localize_batch(images, refine=-1)
    # A missing NeRF checkpoint is a clear error.
    r = run(binary, "--checkpoint", path, "--refine", 1, "--nerf", tmp_path / "none.safetensors")
    assert r.returncode == 2 and "none.safetensors" in r.stderr


def test_unlabelled_test_frames_are_left_out_unless_asked(apr_run, binary, tmp_path):
    """A PMNet_ud run saw `apr.unlabelled_fraction` of the test split without poses: pm-eval
    scores the rest, the same frames as `pmrs.data.split_unlabelled` with the run's seed."""
    cfg, _, path = apr_run
    state = ckpt.read_state(path)
    assert state["unlabelled"] == {"fraction": 0.0, "seed": cfg.seed}
    state["unlabelled"]["fraction"] = 0.5
    ud = tmp_path / "ud.safetensors"
    ckpt.save_checkpoint(ud, ckpt.read_tensors(path), state=state)
    r = run(binary, "--checkpoint", ud, "--json", tmp_path / "r.json", "--data", cfg.data.root)
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    d = cfg.data
    scene = pm_data.load_scene("7scenes", d.root, downsample=d.downsample, world=False,
                               train_every=1, test_every=1)
    unl, labelled = pm_data.split_unlabelled(scene.test, 0.5, seed=cfg.seed)
    assert [f["name"] for f in report["frames"]] == list(labelled.names)
    assert len(unl) > 0 and "left out" in r.stdout
    r = run(binary, "--checkpoint", ud, "--json", tmp_path / "all.json", "--data",
            cfg.data.root, "--include-unlabelled")
    assert r.returncode == 0, r.stderr
    everything = json.loads((tmp_path / "all.json").read_text())
    assert len(everything["frames"]) == len(scene.test)


def test_apr_downsample_reads_smaller_images_and_refines_at_the_nerfs_size(binary, tmp_path):
    """`apr.downsample = 2`: the APR trains on, and pm-eval predicts from, the dataset's images
    halved (2x2 area means), while the NeRF-P keeps the dataset's size; the checkpoint records
    both cameras, and `pm-eval --refine`, `pmrs refine` and the Localizer all refine at the
    NeRF-P's size, with the same poses."""
    from pmrs.cli import main as cli_main
    from pmrs.nerf.train import train
    from pmrs.refine import read_pose_file

    # 64x64 for the NeRF-P, 32x32 for the APR (the backbone needs at least 32 pixels).
    cfg = _tiny_config(tmp_path, 64, 64)
    train(cfg, progress=False)
    c2 = cfgmod.replace(cfg, **{"apr.downsample": 2, "apr.run_name": "apr_ds2"})
    T.train_apr(c2, progress=False)
    path = Path(c2.run_dir) / "apr_ds2" / "best.safetensors"
    state = ckpt.read_state(path)
    assert state["apr"]["downsample"] == 2
    assert state["image_size"] == [32, 32] and state["nerf"]["image_size"] == [64, 64]
    assert state["intrinsics"][0] == pytest.approx(state["nerf"]["intrinsics"][0] / 2)
    half, full = T.load_apr_data(c2), T.load_apr_data(cfg)
    assert half.train_images.shape[1:3] == (32, 32) and half.intrinsics.width == 32
    assert half.nerf_intrinsics.width == 64 and full.nerf_intrinsics is None
    a = half.train_images[:3].float()
    pooled = F.avg_pool2d(full.train_images[:3].float().permute(0, 3, 1, 2), 2)
    # The same frames, one area filter of the full images (8-bit rounding on both sides).
    assert (a - pooled.permute(0, 2, 3, 1)).abs().max() <= 1.0
    assert torch.equal(half.train_c2w, full.train_c2w)
    plain = tmp_path / "plain.txt"
    r = run(binary, "--checkpoint", path, "--poses", plain, "--json", tmp_path / "p.json",
            "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "p.json").read_text())["timing"]["width"] == 32
    r = run(binary, "--checkpoint", path, "--refine", 2, "--poses", tmp_path / "refined.txt",
            "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "cli.txt"
    assert cli_main(["refine", str(path), str(plain), str(out), "--iterations", "2"]) == 0
    a_, b_ = dict(read_pose_file(tmp_path / "refined.txt")), dict(read_pose_file(out))
    assert a_.keys() == b_.keys() and a_
    for name in a_:
        assert torch.allclose(a_[name], b_[name], atol=2e-4), name
    # The Localizer: APR on the photos resized to 32x32, refinement on them at 64x64.
    loc = pmrs.Localizer.load(path)
    assert loc.image_size == (32, 32) and loc.refine_size == (64, 64)
    _localizer_refines_as_refine(cfg, path, loc)
