"""A plain PyTorch NeRF-H / NeRF-P renderer that reads a ``pmrs.nerf.NerfModel``'s variables:
the eager-PyTorch baseline of the rendering benchmarks (the same computation as pmrs' MLP field
with ``n_fine = 0``: a coarse and a fine pass over the same evenly spaced samples, NeRF-W
intervals, colour, depth and the PoseMap features composited with detached weights)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

LAST_DELTA = 100.0  # pmrs.sampling.NERFW_LAST_DELTA (NeRF-W's 1e10, capped)


def encode(x: torch.Tensor, freqs: int) -> torch.Tensor:
    out = [x]
    for k in range(freqs):
        out += [torch.sin(2.0**k * x), torch.cos(2.0**k * x)]
    return torch.cat(out, -1)


def field(p: dict, prefix: str, pts, dirs, hist, cfg: dict):
    lin = lambda name, x: F.linear(x, p[f"{prefix}.{name}.weight"], p[f"{prefix}.{name}.bias"])
    x = encode(pts, cfg["pos_freqs"])
    h = x
    for i in range(cfg["depth"]):
        if cfg["skip"] and i == cfg["skip"]:
            h = torch.cat([x, h], -1)
        h = torch.relu(lin(f"xyz_encoding_{i + 1}", h))
    sigma = F.softplus(lin("static_sigma", h)).squeeze(-1)
    feat = lin("xyz_encoding_final", h)
    r, n = pts.shape[:2]
    d = encode(dirs[:, None, :].expand(r, n, 3), cfg["dir_freqs"])
    a = lin("appearance_embedding", hist).expand(r, -1)[:, None, :].expand(r, n, -1)
    rgb = torch.sigmoid(lin("static_rgb", torch.relu(lin("dir_encoding",
                                                         torch.cat([feat, d, a], -1)))))
    return sigma, rgb, h


def composite(sigma, rgb, t):
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], LAST_DELTA)], 1)
    tau = sigma * delta
    w = torch.exp(-(torch.cumsum(tau, 1) - tau)) * (1 - torch.exp(-tau))
    return w, (w[..., None] * rgb).sum(1)


def render_posemap(p: dict, cfg: dict, origins, dirs, hist, near: float, far: float, n: int):
    """PoseMap features ``[R, C]`` of rays ``[R, 3]`` (the pose branch after the fine pass)."""
    r = origins.shape[0]
    t = torch.linspace(near, far, n, dtype=origins.dtype)[None].expand(r, n)
    pts = origins[:, None] + dirs[:, None] * t[..., None]
    field(p, "coarse", pts, dirs, hist, cfg)  # the coarse pass (its weights are unused here)
    sigma, rgb, h = field(p, "fine", pts, dirs, hist, cfg)
    w, _ = composite(sigma, rgb, t)
    hidden = torch.relu(F.linear(h, p["pose.pose_1.weight"], p["pose.pose_1.bias"]))
    per_sample = F.linear(hidden, p["pose.pose_2.weight"], p["pose.pose_2.bias"])
    return (w.detach()[..., None] * per_sample).sum(1)
