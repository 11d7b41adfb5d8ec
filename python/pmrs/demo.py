"""``make demo``: the main job on the built-in default scene.

The full pipeline (built-in scene -> NeRF-H -> NeRF-P -> PMNet -> PMNet_ud -> pm-eval) does
not exist yet. Until it does, this demo runs the largest real pieces that exist:

0. the built-in synthetic room: a dataset in the 7-Scenes layout (training loops and a separate
   test path), loaded back with its automatic world set-up (``pmrs.synthetic``, ``pmrs.data``),
   and the error of always predicting the mean training pose (the floor an APR must beat);

then the rendering core ``pm-render`` end to end on an analytic volumetric scene:

1. cameras on a ring around the scene, rays through every pixel (``pmrs.camera``);
2. box bounds, stratified coarse samples, hierarchical fine samples (``pmrs.sampling``);
3. an analytic density/colour field, composited with the fused Rust kernel and checked
   against the libtorch backend (``pmrs.composite``);
4. a PoseMap-sized feature map (30 x 53 x 256 at 480x854) rendered on the PoseMap grid, with
   gradients flowing back into the camera pose (what L_posemap needs);
5. random view synthesis perturbations of the poses and the pose metrics between them
   (``pmrs.rvs``, ``pmrs.metrics``).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import torch

import pmrs
from pmrs import camera, data, metrics, rvs, sampling, synthetic

OUT = Path(os.environ.get("PMRS_OUT", "out"))


def look_at_ring(n: int, radius: float, height: float) -> torch.Tensor:
    """``n`` c2w poses (OpenGL axes) on a ring, looking at the origin: ``[n, 3, 4]``."""
    poses = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = torch.tensor([radius * math.cos(a), height, radius * math.sin(a)])
        back = eye / eye.norm()  # camera +z points away from the target
        right = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0]), back)
        right = right / right.norm()
        up = torch.linalg.cross(back, right)
        poses.append(torch.cat([torch.stack([right, up, back], 1), eye[:, None]], 1))
    return torch.stack(poses)


def field(points: torch.Tensor, pose_dependent: torch.Tensor | None = None):
    """Analytic scene: a soft sphere of radius 1 with a colour gradient, and a floor slab."""
    r = points.norm(dim=-1)
    sphere = 30.0 * torch.sigmoid((1.0 - r) * 40.0)
    floor = 30.0 * torch.sigmoid((-1.2 - points[..., 1]) * 40.0)
    sigma = sphere + floor
    colour = torch.stack(
        [0.5 + 0.5 * torch.tanh(points[..., 0]), 0.5 + 0.5 * torch.tanh(points[..., 1]),
         0.5 + 0.5 * torch.tanh(points[..., 2])], -1)
    colour = torch.where((floor > sphere)[..., None], torch.full_like(colour, 0.6), colour)
    return sigma, colour


def render(c2w: torch.Tensor, k: camera.Intrinsics, backend: str, seed: int = 0):
    rays = camera.image_rays(c2w, k)
    o = rays.origins.reshape(-1, 3)
    d = rays.directions.reshape(-1, 3)
    near, far = sampling.near_far_aabb(o, d, [-2.0, -1.6, -2.0], [2.0, 1.6, 2.0], min_near=0.1)
    t = sampling.stratified(near, far + 1e-3, 32, seed=seed)
    sigma, rgb = field(sampling.points(o, d, t))
    coarse = pmrs.composite(sigma, sampling.deltas(t), rgb, t=t, background=1.0, backend=backend)
    t_fine = sampling.importance(t, coarse.weights, 32, seed=seed + 1)
    sigma, rgb = field(sampling.points(o, d, t_fine))
    fine = pmrs.composite(sigma, sampling.deltas(t_fine), rgb, t=t_fine, background=1.0,
                          backend=backend)
    return fine, rays.origins.shape[:3]


def main() -> None:
    torch.manual_seed(0)
    print(f"pmrs {pmrs.__version__} (torch {torch.__version__}, {torch.get_num_threads()} threads)")
    print("The full PoseMap pipeline (NeRF-P, APR training, pm-eval) is not built yet; this demo")
    print("runs the largest real pieces that exist: the built-in scene and its dataset, then the")
    print("rendering core pm-render end to end on an analytic volumetric scene.\n")

    start = time.perf_counter()
    ds = synthetic.write_dataset(OUT / "demo" / "room", seed=0)
    scene = data.load_scene("synthetic", ds.root, train_every=1)
    took = time.perf_counter() - start
    test_gt = scene.test.poses(world=False)
    mean_pose = scene.train.poses(world=False).mean(0, keepdim=True).expand_as(test_gt)
    t_err, r_err = metrics.pose_errors(mean_pose, test_gt)
    base = metrics.summarize(t_err, r_err)
    print(f"0.   built-in scene: {len(scene.train)} training + {len(scene.test)} test frames "
          f"({ds.intrinsics.width}x{ds.intrinsics.height}) written and loaded in {took:.2f} s -> {ds.root}")
    print(f"     world set-up: scale {scene.world['scale']:.3f}, near {scene.world['near']:.2f}, "
          f"far {scene.world['far']:.2f} (file {scene.world_file})")
    print(f"     mean-training-pose baseline on the test path: median {base.t_err_median_m:.3f} m, "
          f"{base.r_err_median_deg:.1f} deg")
    print(f"     a test image: {scene.test.paths[0]}\n")

    c2w = look_at_ring(8, radius=4.0, height=1.0)
    k = camera.Intrinsics.from_fov_x(160, 120, fov_x_rad=0.9)
    start = time.perf_counter()
    fused, shape = render(c2w, k, "fused")
    t_fused = time.perf_counter() - start
    start = time.perf_counter()
    ref, _ = render(c2w, k, "torch")
    t_torch = time.perf_counter() - start
    img = fused.values.reshape(*shape, 3)
    diff = (fused.values - ref.values).abs().max().item()
    print(f"1-3. rendered {shape[0]} views of {shape[2]}x{shape[1]} px, 32 coarse + 32 fine samples/ray:")
    print(f"     fused kernel {t_fused:.2f} s, libtorch backend {t_torch:.2f} s, max |diff| {diff:.1e}")
    print(f"     opacity: mean {fused.opacity.mean():.3f}; centre pixel depth "
          f"{fused.depth.reshape(*shape)[0, shape[1] // 2, shape[2] // 2]:.3f} m "
          f"(camera 4.12 m from the centre of a unit sphere: expect ~3.12)")
    print("     mean colour (RGB) " + ", ".join(f"{c:.3f}" for c in img.mean(dim=(0, 1, 2)).tolist()))

    # 4. PoseMap: 256-d features per sample, composited on the 30x53 grid of a 480x854 image.
    k_full = camera.Intrinsics.from_fov_x(854, 480, fov_x_rad=1.0)
    pose = c2w[:1].clone().requires_grad_()
    grid = camera.posemap_rays(pose, k_full)
    o, d = grid.origins.reshape(-1, 3), grid.directions.reshape(-1, 3)
    t = sampling.stratified(torch.full((o.shape[0],), 2.0), torch.full((o.shape[0],), 6.0), 64)
    pts = sampling.points(o, d, t)
    sigma, _ = field(pts)
    proj = torch.randn(pmrs.positional_encoding(pts[:1, :1], 4).shape[-1], 256) / 8
    feats = torch.relu(pmrs.positional_encoding(pts, 4) @ proj)
    start = time.perf_counter()
    posemap = pmrs.composite(sigma, sampling.deltas(t), feats).values.reshape(1, *grid.origins.shape[1:3], 256)
    target = posemap.detach() + 0.1 * torch.randn_like(posemap)
    loss = 1 - torch.nn.functional.cosine_similarity(posemap.flatten(), target.flatten(), dim=0)
    loss.backward()
    print(f"\n4.   PoseMap {tuple(posemap.shape)} rendered and back-propagated in "
          f"{time.perf_counter() - start:.2f} s; |d loss / d c2w| = {pose.grad.norm():.3e}")

    # 5. RVS perturbations and pose metrics.
    perturbed = rvs.perturb_poses(c2w, trans_m=0.2, rot_deg=10.0, seed=0)
    t_err, r_err = metrics.pose_errors(perturbed, c2w)
    summary = metrics.summarize(t_err, r_err)
    print(f"\n5.   RVS (0.2 m / 10 deg) on {len(c2w)} poses: median {summary.t_err_median_m:.3f} m, "
          f"{summary.r_err_median_deg:.2f} deg; recall {summary.recalls}")
    print("\ndemo finished: built-in scene and rendering core only (the PoseMap pipeline is pending).")


if __name__ == "__main__":
    main()
