"""The floor of the RGB stage: a plain gsplat training loop with no nerfstudio in it.

    python benchmarks/raw_gsplat_loop.py --data SCENE --steps 3000 --out DIR

The scene is read once with the package's dataparser (the same cameras, images and seed points as
``ns-train openinsgaussian --data SCENE``), then the loop is what gsplat's own examples do:
``gsplat.rasterization`` with SH evaluated by gsplat, L1 + SSIM (0.8 / 0.2, pytorch_msssim's SSIM as
splatfacto's), one Adam per parameter with the model's learning rates (the centres' decaying
exponentially over the run), and gsplat's ``DefaultStrategy`` with the model's densification settings.
The Gaussians start as the model's do (seed points, scales from the three nearest neighbours, random
rotations, opacity 0.1, SH degree 3 raised every ``sh_degree_interval`` steps). Images stay on the
GPU as uint8. Full resolution from the first step: compare with ``--pipeline.model.num-downscales 0``.

CUDA is synchronised every 100 steps only. ``DIR/raw_gsplat_loop.json``: ms per step (the mean of the
steps after the first 100, and per 100-step window), Gaussians at the end, peak GPU memory.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch


def load_scene(data: Path, device: torch.device):
    from PIL import Image

    from oig_nerfstudio.data.dataparser import OIGDataParserConfig

    out = OIGDataParserConfig(data=data).setup().get_dataparser_outputs("train")
    cams = out.cameras
    images = torch.stack([torch.from_numpy(np.array(Image.open(f).convert("RGB"))) for f in out.image_filenames])
    c2w = cams.camera_to_worlds.float()
    R = c2w[:, :3, :3] * torch.tensor([1.0, -1.0, -1.0])  # OpenGL -> OpenCV axes
    t = c2w[:, :3, 3:4]
    viewmats = torch.zeros(len(c2w), 4, 4)
    viewmats[:, 3, 3] = 1.0
    viewmats[:, :3, :3] = R.transpose(1, 2)
    viewmats[:, :3, 3:4] = -R.transpose(1, 2) @ t
    Ks = torch.zeros(len(c2w), 3, 3)
    Ks[:, 0, 0], Ks[:, 1, 1] = cams.fx[:, 0], cams.fy[:, 0]
    Ks[:, 0, 2], Ks[:, 1, 2], Ks[:, 2, 2] = cams.cx[:, 0], cams.cy[:, 0], 1.0
    pts = out.metadata["points3D_xyz"].float()
    rgb = out.metadata["points3D_rgb"].float() / 255.0
    W, H = int(cams.width[0]), int(cams.height[0])
    return images.to(device), viewmats.to(device), Ks.to(device), W, H, pts, rgb


def init_gaussians(pts: torch.Tensor, rgb: torch.Tensor, sh_degree: int, device: torch.device):
    from sklearn.neighbors import NearestNeighbors

    x = pts.numpy()
    dist, _ = NearestNeighbors(n_neighbors=4).fit(x).kneighbors(x)
    avg = torch.from_numpy(dist[:, 1:]).float().mean(-1, keepdim=True).clamp_min(1e-7)
    n = pts.shape[0]
    u, v, w = torch.rand(n), torch.rand(n), torch.rand(n)
    quats = torch.stack([torch.sqrt(1 - u) * torch.sin(2 * math.pi * v), torch.sqrt(1 - u) * torch.cos(2 * math.pi * v),
                         torch.sqrt(u) * torch.sin(2 * math.pi * w), torch.sqrt(u) * torch.cos(2 * math.pi * w)], -1)
    dim_sh = (sh_degree + 1) ** 2
    shs = torch.zeros(n, dim_sh, 3)
    shs[:, 0] = (rgb - 0.5) / 0.28209479177387814
    params = {
        "means": pts, "scales": torch.log(avg.repeat(1, 3)), "quats": quats,
        "features_dc": shs[:, 0], "features_rest": shs[:, 1:], "opacities": torch.logit(torch.full((n, 1), 0.1)),
    }
    return torch.nn.ParameterDict({k: torch.nn.Parameter(v.to(device).contiguous()) for k, v in params.items()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--background", choices=["black", "white"], default="white")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--device", default="cuda", help="cuda (gsplat's kernels) or cpu (the torch reference, a smoke test)")
    args = parser.parse_args()

    from gsplat.strategy import DefaultStrategy
    from pytorch_msssim import SSIM

    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModelConfig
    from oig_nerfstudio.model.rendering import rasterization

    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    backend = "gsplat" if device.type == "cuda" else "torch"
    cuda = device.type == "cuda"
    cfg = OpenInsGaussianModelConfig()
    images, viewmats, Ks, W, H, pts, rgb = load_scene(args.data, device)
    params = init_gaussians(pts, rgb, cfg.sh_degree, device)
    lrs = {"means": 1.6e-4, "features_dc": 0.0025, "features_rest": 0.0025 / 20, "opacities": 0.05, "scales": 0.005,
           "quats": 0.001}
    optimizers = {k: torch.optim.Adam([{"params": params[k], "lr": lr, "name": k}], eps=1e-15) for k, lr in lrs.items()}
    sched = torch.optim.lr_scheduler.ExponentialLR(optimizers["means"], gamma=0.01 ** (1.0 / args.steps))
    strategy = DefaultStrategy(
        prune_opa=cfg.cull_alpha_thresh, grow_grad2d=cfg.densify_grad_thresh, grow_scale3d=cfg.densify_size_thresh,
        grow_scale2d=cfg.split_screen_size, prune_scale3d=cfg.cull_scale_thresh, prune_scale2d=cfg.cull_screen_size,
        refine_scale2d_stop_iter=cfg.stop_screen_size_at, refine_start_iter=cfg.warmup_length,
        refine_stop_iter=cfg.stop_split_at, reset_every=cfg.reset_alpha_every * cfg.refine_every,
        refine_every=cfg.refine_every, pause_refine_after_reset=len(images) + cfg.refine_every,
        absgrad=cfg.use_absgrad, revised_opacity=False, verbose=False,
    )
    state = strategy.initialize_state(scene_scale=1.0)
    ssim = SSIM(data_range=1.0, size_average=True, channel=3).to(device)
    bg = torch.ones(3, device=device) if args.background == "white" else torch.zeros(3, device=device)
    order: list = []
    windows, t0 = [], None
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    sync()
    start = time.perf_counter()
    for step in range(args.steps):
        if not order:
            order = torch.randperm(len(images)).tolist()
        i = order.pop()
        gt = images[i].float() / 255.0
        sh_degree = min(step // cfg.sh_degree_interval, cfg.sh_degree)
        colors = torch.cat([params["features_dc"][:, None, :], params["features_rest"]], dim=1)
        render, alpha, info = rasterization(
            backend, means=params["means"], quats=params["quats"], scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]).squeeze(-1), colors=colors, viewmats=viewmats[i:i + 1],
            Ks=Ks[i:i + 1], width=W, height=H, sh_degree=sh_degree, packed=False, absgrad=cfg.use_absgrad,
            rasterize_mode=cfg.rasterize_mode, near_plane=0.01,
        )
        pred = torch.clamp(render[0] + (1 - alpha[0]) * bg, 0.0, 1.0)
        strategy.step_pre_backward(params, optimizers, state, step, info)
        l1 = (gt - pred).abs().mean()
        loss = 0.8 * l1 + 0.2 * (1 - ssim(gt.permute(2, 0, 1)[None], pred.permute(2, 0, 1)[None]))
        loss.backward()
        strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        sched.step()
        if step % 100 == 0:
            sync()
            now = time.perf_counter()
            if t0 is not None:
                windows.append((now - t0) * 10.0)  # ms per step over the last 100 steps
            t0 = now
    sync()
    total = time.perf_counter() - start
    later = windows[1:] if len(windows) > 1 else windows
    result = {
        "steps": args.steps, "width": W, "height": H, "views": len(images),
        "ms_per_step": float(np.mean(later)) if later else None,
        "ms_per_step_windows": [round(w, 3) for w in windows],
        "seconds": total, "gaussians_start": int(pts.shape[0]), "gaussians_end": int(params["means"].shape[0]),
        "peak_memory_gb": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
        "final_l1": float(l1), "device": torch.cuda.get_device_name() if cuda else "cpu",
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "raw_gsplat_loop.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "ms_per_step_windows"}))


if __name__ == "__main__":
    main()
