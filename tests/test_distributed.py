"""Data-parallel training (pmrs.distributed) with 2 processes on CPU (gloo, started by
torchrun as a user would): after k steps the parameters equal those of one process with the
combined batch, and a 2-process run stopped and resumed (at 2 processes, or at 1) equals one
that was not interrupted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import pmrs
from pmrs import config as cfgmod
from pmrs.distributed import Context
from pmrs.nerf import checkpoint as ckpt

# Float tolerance: the combined gradient is a sum of two weighted halves instead of one mean,
# so it agrees to rounding. Adam divides by the root of the squared gradient's average, which
# turns rounding in a gradient near zero (a unit that barely fires) into a step of up to the
# learning rate: so nearly every number must agree closely, and the rare one (at most RARE of
# them) within the run's learning rate times its steps (measured: 1 of 9472 weights of the
# pose branch off by 2.7e-4 after 6 steps at lr 5e-4; one VGG weight by 2.1e-3 after 4 steps
# at lr 1e-3).
# A VGG-16 trained from scratch has many such gradients (0.6 % of its 14.8 M numbers were
# off after 4 steps), so the APR's own check is its logged gradient norms: those of the
# all-reduced gradients, at every step, against the single process's.
TOL = dict(rtol=1e-4, atol=2e-5)
RARE, RARE_APR = 1e-3, 2e-2


@pytest.mark.parametrize("world", [1, 2, 3, 5])
@pytest.mark.parametrize("n", [0, 1, 2, 7, 8, 4096])
def test_shares_cover_the_batch_once(world, n):
    parts = [list(range(n))[Context(rank=r, world=world).share(n)] for r in range(world)]
    assert [i for p in parts for i in p] == list(range(n))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert sum(Context(rank=r, world=world).weight(n) for r in range(world)) == \
        pytest.approx(1.0 if n else 0.0)


def test_single_process_context_is_inert():
    ctx = pmrs.distributed.context("cpu")
    assert not ctx.active and ctx.main and ctx.share(5) == slice(0, 5)
    g = [torch.ones(3), None]
    out = ctx.reduce_grads(g, 0.5, [torch.zeros(3), torch.zeros(2)])
    assert torch.equal(out[0], torch.full((3,), 0.5)) and out[1] is None
    assert ctx.gather(3) == [3] and ctx.any(True) and not ctx.any(False)


@pytest.mark.parametrize("field", ["mlp", "hash"])
def test_a_share_renders_what_the_whole_batch_renders(field):
    """``RenderSettings.first_ray``: a rank's share of a batch of rays (or of PoseMap poses)
    gets the jitter it gets in the whole batch, so each ray's render is the same."""
    from pmrs import nerf

    torch.manual_seed(0)
    extra = dict(field="hash", hash_levels=4, hash_log2_table_size=10, hash_max_resolution=32,
                 hash_bound=1.0, occupancy_resolution=8) if field == "hash" else {}
    m = nerf.NerfModel(width=16, depth=2, skip=1, pos_freqs=3, dir_freqs=2, appearance_dim=4,
                       transient=False, pose_feature_dim=8, **extra)
    s = nerf.RenderSettings(near=0.3, far=2.5, n_coarse=8, n_fine=4, march_steps=12, seed=7)
    o = torch.randn(10, 3) * 0.1
    d = torch.nn.functional.normalize(torch.randn(10, 3) - torch.tensor([0, 0, 2.0]), dim=-1)
    h = torch.full((10, 10), 0.1)
    with torch.no_grad():
        whole = m.render_rays(o, d, h, s).rgb
        part = m.render_rays(o[4:9], d[4:9], h[4:9], s.replace(first_ray=4)).rgb
        unshifted = m.render_rays(o[4:9], d[4:9], h[4:9], s).rgb
    torch.testing.assert_close(part, whole[4:9], rtol=1e-6, atol=1e-7)
    assert not torch.allclose(unshifted, whole[4:9], rtol=1e-6, atol=1e-7)  # the jitter counts
    k = pmrs.camera.Intrinsics(20.0, 20.0, 16.0, 12.0, 32, 24)
    c2w = torch.eye(4)[:3].repeat(3, 1, 1)
    c2w[:, 2, 3] = torch.tensor([1.5, 1.6, 1.7])
    hist = torch.full((3, 10), 0.1)
    with torch.no_grad():
        pm = m.render_posemap(c2w, k, hist, s, stride=8)
        cells = (24 // 8) * (32 // 8)
        pm_part = m.render_posemap(c2w[1:], k, hist[1:], s.replace(first_ray=cells), stride=8)
    torch.testing.assert_close(pm_part, pm[1:], rtol=1e-6, atol=1e-7)


def _torchrun(n: int, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc_per_node={n}", "-m", "pmrs", *args, "--no-progress"]
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout}\n{r.stderr}"
    return r


def _single(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(k, None)
    r = subprocess.run([sys.executable, "-m", "pmrs", *args, "--no-progress"], cwd=cwd,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{r.stdout}\n{r.stderr}"
    return r


def _params(path: Path) -> dict[str, torch.Tensor]:
    return ckpt.read_tensors(path)


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], what: str,
                 max_off: float, rare: float = RARE) -> None:
    assert a.keys() == b.keys()
    total = off = 0
    for k in a:
        if not a[k].is_floating_point():
            assert torch.equal(a[k], b[k]), (what, k)
            continue
        x, y = a[k].double(), b[k].double()
        bad = (x - y).abs() > TOL["atol"] + TOL["rtol"] * y.abs()
        total, off = total + x.numel(), off + int(bad.sum())
        assert float((x - y).abs().max()) <= max_off, (what, k, float((x - y).abs().max()))
    assert total and off <= rare * total, (what, off, total)


# The fixture's learning rates times steps (stage 1 1e-2 x 8; the APR 1e-3 x 4, fine-tuning
# fewer steps at a lower rate).
NERF_OFF, APR_OFF = 8e-2, 4e-3


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("dist")
    root = base / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=40, height=32, train_sequences=2,
                                 test_sequences=1, frames_per_sequence=12)
    cfg = cfgmod.load_config(preset="quick", overrides=[
        f"data.root={root}", f"run_dir={base / 'unused'}", "data.downsample=1",
        "data.max_eval_images=3", "model.field=hash", "model.hash_log2_table_size=12",
        "model.hash_max_resolution=64", "model.width=16", "model.pose_feature_dim=8",
        "render.march_steps=24", "stage1.steps=8", "stage1.batch_rays=128", "stage1.lr=1e-2",
        "stage1.eval_every=4", "stage1.checkpoint_every=4", "stage1.occupancy_every=4",
        "stage2.steps=6", "stage2.batch_poses=3", "stage2.eval_every=3",
        "stage2.checkpoint_every=3",
        # The APR without batch norm and without L_image (the two terms that see only a
        # rank's share), every other term on from the first step.
        "apr.backbone=vgg16", "apr.experiment=4", "apr.steps=4", "apr.batch_size=4",
        "apr.lr=1e-3", "apr.lr_final=1e-4", "apr.w_image=0", "apr.w_rvs=1.0",
        "apr.posemap_start=0", "apr.rvs_batch=2", "apr.rvs_pool=4", "apr.rvs_refresh_every=2",
        "apr.feature_dim=8", "apr.log_every=1", "apr.eval_every=2", "apr.checkpoint_every=2", "apr.val_stride=6",
        "apr.unlabelled_fraction=0.3", "finetune.steps=2", "finetune.batch_size=2",
        "finetune.eval_every=1", "finetune.checkpoint_every=1", "device=cpu"])
    path = base / "config.toml"
    cfgmod.save_config(cfg, path)
    return base, path


@pytest.fixture(scope="module")
def nerf_runs(scene) -> tuple[Path, Path, subprocess.CompletedProcess]:
    """The fixture's NeRF trained by one process and by two."""
    base, config = scene
    one, two = base / "nerf1", base / "nerf2"
    _single(["nerf", "train", "--config", str(config), "--run-dir", str(one)], base)
    r = _torchrun(2, ["nerf", "train", "--config", str(config), "--run-dir", str(two)], base)
    return one, two, r


def test_nerf_two_processes_equal_one(nerf_runs):
    one, two, r = nerf_runs
    assert "held-out PSNR" in r.stdout and r.stdout.count("held-out PSNR") == 1  # rank 0
    a, b = ckpt.latest_checkpoint(one), ckpt.latest_checkpoint(two)
    assert a.name == b.name
    _assert_same(_params(a), _params(b), "nerf", NERF_OFF)
    s1 = json.loads((one / "summary.json").read_text())
    s2 = json.loads((two / "summary.json").read_text())
    assert s2["world_size"] == 2 and s2["reduced_bytes"] > 0 and "world_size" not in s1
    # Evaluation is sharded and gathered: the same views, the same figures.
    assert s1["final"]["psnr"] == pytest.approx(s2["final"]["psnr"], abs=1e-3)
    # Only rank 0 wrote: one metrics file, no stray temporaries.
    assert not list(two.glob(".*.tmp"))


def test_nerf_resume_at_any_world_size(scene, nerf_runs):
    base, config = scene
    full, part, other = nerf_runs[1], base / "nerf_part", base / "nerf_other"
    args = ["nerf", "train", "--config", str(config)]
    _torchrun(2, [*args, "--run-dir", str(part), "--stop-after", "10"], base)
    r = _torchrun(2, [*args, "--run-dir", str(part), "--resume"], base)
    assert "held-out PSNR" in r.stdout
    _assert_same(_params(ckpt.latest_checkpoint(full)), _params(ckpt.latest_checkpoint(part)),
                 "nerf resumed at 2", NERF_OFF)
    _torchrun(2, [*args, "--run-dir", str(other), "--stop-after", "5"], base)
    _single([*args, "--run-dir", str(other), "--resume"], base)
    _assert_same(_params(ckpt.latest_checkpoint(full)), _params(ckpt.latest_checkpoint(other)),
                 "nerf resumed at 1", NERF_OFF)


def _logged(run: Path, split: str) -> list[dict]:
    """The ``metrics.jsonl`` lines of a run folder for one split (``"train"``, ``"val"``)."""
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r.get("split") == split]


@pytest.mark.parametrize("rvs_batch,blocks", [(2, "none"), (1, "projection")])
def test_apr_head_rule_two_processes_equal_one(scene, nerf_runs, rvs_batch, blocks):
    """apr.balance_on = "head": the head gradients reduced per term and the whole gradient once
    give two processes the single process's run; with one RVS view a step, the rank without
    it takes two passes where the other (and the single process) takes one; that run also
    takes the rule per pose block (apr.balance_blocks: each block's head gradients reduced)."""
    base, config = scene
    nerf = nerf_runs[0]
    apr = ["apr", "train", "--config", str(config), "--run-dir", str(nerf), "--set",
           "apr.balance_on=head", "--set", f"apr.rvs_batch={rvs_batch}",
           "--set", f"apr.balance_blocks={blocks}"]
    if blocks == "projection":
        apr += ["--set", "apr.project_conflicts=true"]
    _single([*apr, "--set", f"apr.run_name=head_a{rvs_batch}"], base)
    _torchrun(2, [*apr, "--set", f"apr.run_name=head_b{rvs_batch}"], base)
    one, two = nerf / f"head_a{rvs_batch}", nerf / f"head_b{rvs_batch}"
    _assert_same(_params(ckpt.latest_checkpoint(one)), _params(ckpt.latest_checkpoint(two)),
                 "apr head", APR_OFF, RARE_APR)
    t1, t2 = _logged(one, "train"), _logged(two, "train")
    assert len(t1) == len(t2) == 4
    keys = ["L_pose", "L_posemap", "L_rvs_posemap", "gnorm_pose", "gnorm_posemap", "grad_norm"]
    if blocks != "none":
        keys += ["gnorm_posemap_rot", "gnorm_posemap_trans", "cos_posemap_rot"]
    for k in keys:
        assert t1[0][k] == pytest.approx(t2[0][k], rel=1e-5, abs=1e-9), k


def test_apr_and_finetune_two_processes_equal_one(scene, nerf_runs):
    base, config = scene
    nerf = nerf_runs[0]
    # Both APR runs train against the same frozen NeRF-P (one run directory, two run names).
    apr = ["apr", "train", "--config", str(config), "--run-dir", str(nerf)]
    _single([*apr, "--set", "apr.run_name=apr_a"], base)
    r = _torchrun(2, [*apr, "--set", "apr.run_name=apr_b"], base)
    assert r.stdout.count("test (best validation model)") == 1
    one, two = nerf / "apr_a", nerf / "apr_b"
    _assert_same(_params(ckpt.latest_checkpoint(one)), _params(ckpt.latest_checkpoint(two)),
                 "apr", APR_OFF, RARE_APR)
    _assert_same(_params(one / "best.safetensors"), _params(two / "best.safetensors"),
                 "apr best", APR_OFF, RARE_APR)
    # The logged per-term statistics are the whole batch's: the losses and the norms of the
    # all-reduced gradients equal the single process's, to rounding at the first step (the
    # same parameters), then within the drift the parameters picked up (see TOL).
    t1, t2 = _logged(one, "train"), _logged(two, "train")
    assert len(t1) == len(t2) == 4
    for i, (a, b) in enumerate(zip(t1, t2)):
        for k in ("L_pose", "L_posemap", "L_rvs", "L_rvs_posemap", "gnorm_pose", "gnorm_rvs",
                  "grad_norm"):
            assert a[k] == pytest.approx(b[k], rel=1e-5 if i == 0 else 1e-2, abs=1e-9), \
                (a["step"], k)
    v1, v2 = _logged(one, "val")[-1], _logged(two, "val")[-1]
    assert v1["n"] == v2["n"] and v1["median_t_err_m"] == pytest.approx(v2["median_t_err_m"],
                                                                        rel=1e-3)
    # PMNet_ud from the same start (batch norm in evaluation mode there: exact, as the rest).
    ft = ["apr", "finetune", "--config", str(config), "--run-dir", str(nerf), "--experiment",
          "6"]
    _single([*ft, "--set", "finetune.init=apr_a", "--set", "finetune.run_name=ud_a"], base)
    _torchrun(2, [*ft, "--set", "finetune.init=apr_a", "--set", "finetune.run_name=ud_b"], base)
    _assert_same(_params(nerf / "ud_a" / "best.safetensors"),
                 _params(nerf / "ud_b" / "best.safetensors"), "finetune", APR_OFF, RARE_APR)
