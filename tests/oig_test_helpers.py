"""Small helpers shared by the tests (importable: pytest puts tests/ on sys.path)."""

import numpy as np
import torch


def eval_psnr(pipeline) -> float:
    """Mean PSNR of a pipeline's model over its eval images."""
    model = pipeline.model
    was_training = model.training
    model.eval()
    vals = []
    for cam, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
        with torch.no_grad():
            out = model.get_outputs_for_camera(cam)
        vals.append(model.get_image_metrics_and_images(out, batch)[0]["psnr"])
    model.train(was_training)
    return float(np.mean(vals))


def random_sam(dim: int = 32, grid: int = 16, encoder_depth: int = 2, seed: int = 0):
    """A small random-weight SAM (segment-anything's own modules, unpatched, frozen, eval mode).

    ``dim`` channels in the prompt encoder and mask decoder (8 heads from 64 on, as SAM's 256),
    a ``grid`` x ``grid`` image embedding (input ``16 * grid`` px), an ``encoder_depth``-block ViT.
    """
    from functools import partial

    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        encoder = ImageEncoderViT(
            depth=encoder_depth, embed_dim=32, img_size=grid * 16, mlp_ratio=2, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=2, patch_size=16, qkv_bias=True, use_rel_pos=True, global_attn_indexes=[encoder_depth - 1],
            window_size=4, out_chans=dim,
        )
        prompt = PromptEncoder(embed_dim=dim, image_embedding_size=(grid, grid), input_image_size=(grid * 16, grid * 16), mask_in_chans=8)
        decoder = MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=2, embedding_dim=dim, mlp_dim=2 * dim, num_heads=2 if dim < 64 else 8),
            transformer_dim=dim, iou_head_depth=3, iou_head_hidden_dim=dim,
        )
        sam = Sam(encoder, prompt, decoder, pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])
    return sam.eval().requires_grad_(False)


def make_model(metadata=None, **config):
    """A model of 40 random Gaussians on the torch rasterizer (no data, no training)."""
    from nerfstudio.data.scene_box import SceneBox

    from oig_nerfstudio.model import openinsgaussian as O

    config.setdefault("rasterizer_backend", "torch")
    cfg = O.OpenInsGaussianModelConfig(**config)
    gen = torch.Generator().manual_seed(0)
    points = (torch.rand(40, 3, generator=gen) - 0.5, torch.randint(0, 255, (40, 3), generator=gen, dtype=torch.uint8))
    return cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=2,
                     seed_points=points, metadata=metadata or {})


def camera():
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.eye(4)[:3].unsqueeze(0)
    c2w[0, 2, 3] = 2.0  # 2 units behind the origin, looking down -z at the Gaussians
    cam = Cameras(camera_to_worlds=c2w, fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    cam.metadata = {"cam_idx": 0}
    return cam
