"""The README's figure: what OpenInsGaussian computes, on a SYNTHETIC scene, in four panels.

    python docs/make_figure.py --out docs/figure.png --device cuda --width 480 --height 360
    python docs/make_figure.py --out figure_cpu.png --device cpu --width 96 --height 72   # a quick CPU check
    python docs/make_figure.py --out fig.png --load-config outputs/.../config.yml --text "red ball"  # a run you have

Makes a synthetic scene (``oig-synthetic``'s generator: objects on a checker floor, stand-in
embeddings, not CLIP features), trains it with the demo's compressed schedule (``ns-train
openinsgaussian``; gsplat's kernels on CUDA, the PyTorch rasterizer on the CPU), asks a text query
and draws, from one training camera:

1. the RGB render of the trained 3D Gaussians;
2. the instances: every Gaussian in the colour of its codebook leaf;
3. the relevancy of each leaf's language to the text;
4. the answer: the selected Gaussians rendered in colour over the dimmed scene, outlined, with the
   query text written on it.

The panels are composed with PIL (:func:`compose_figure`). Work files go to ``--work`` (default: a
temporary folder, removed afterwards).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

TITLES = ("RGB render (3D Gaussians)", "instances (codebook leaves)", "relevancy to the text", "answer")
"""Panel titles, in order."""
BACKGROUND = (255, 255, 255)
INK = (30, 30, 30)
HIGHLIGHT = (230, 40, 30)
"""Outline colour of the answer."""
MIN_PANEL_WIDTH = 240
"""Smaller renders are enlarged (nearest neighbour) to at least this width, so that the titles fit."""


def _font(size: int):
    """A scalable sans-serif font (matplotlib's DejaVu Sans, else PIL's default) at ``size`` pixels."""
    from PIL import ImageFont

    try:
        from matplotlib import font_manager

        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)
    except Exception:  # no matplotlib, or no TrueType support
        try:
            return ImageFont.load_default(size=size)
        except TypeError:  # Pillow < 10.1
            return ImageFont.load_default()


def highlight(scene: np.ndarray, selection: np.ndarray, alpha: np.ndarray, outline: int = 2) -> np.ndarray:
    """The answer drawn over the scene: the ``selection`` rendered alone ([H, W, 3] in [0, 1]) where its
    ``alpha`` [H, W] > 0.5, elsewhere the ``scene`` render dimmed (greyed and lightened), and an
    ``outline``-pixel red edge around the selection. uint8 [H, W, 3]"""
    mask = alpha > 0.5
    dim = 0.55 + 0.35 * scene.mean(-1, keepdims=True)  # a light grey version of the scene
    out = np.where(mask[..., None], selection, np.broadcast_to(dim, scene.shape))
    grown = mask.copy()
    for _ in range(max(0, outline)):  # dilate by one pixel (4-neighbourhood) per step
        g = grown.copy()
        g[1:] |= grown[:-1]
        g[:-1] |= grown[1:]
        g[:, 1:] |= grown[:, :-1]
        g[:, :-1] |= grown[:, 1:]
        grown = g
    img = (out.clip(0, 1) * 255 + 0.5).astype(np.uint8)
    img[grown & ~mask] = HIGHLIGHT
    return img


def compose_figure(panels: Sequence[np.ndarray], titles: Sequence[str], query: str, caption: str = "",
                   answer_panel: Optional[int] = None, upscale: int = 1):
    """Panels side by side under their titles, the query written on the answer panel, a caption below.

    Args:
        panels: uint8 [H, W, 3] images of one size.
        titles: one per panel.
        query: the text query, written in quotes on ``answer_panel`` (default: the last panel).
        caption: one line under the panels.
        upscale: integer nearest-neighbour enlargement of the panels (small renders stay sharp).

    Returns:
        a PIL image.
    """
    from PIL import Image, ImageDraw

    if not panels or len(panels) != len(titles):
        raise ValueError(f"got {len(panels)} panels and {len(titles)} titles: give one title per panel")
    h, w = panels[0].shape[:2]
    if any(p.shape[:2] != (h, w) for p in panels):
        raise ValueError("the panels must have one size")
    up = max(1, int(upscale))
    h, w = h * up, w * up
    size = max(11, h // 16)
    font, small = _font(size), _font(max(10, int(size * 0.8)))
    gap, top = max(6, w // 40), int(size * 1.8)
    bottom = int(size * 1.8) if caption else gap
    fig = Image.new("RGB", (len(panels) * w + (len(panels) + 1) * gap, top + h + bottom), BACKGROUND)
    draw = ImageDraw.Draw(fig)
    answer = len(panels) - 1 if answer_panel is None else answer_panel
    for i, (panel, title) in enumerate(zip(panels, titles)):
        x = gap + i * (w + gap)
        img = Image.fromarray(np.ascontiguousarray(panel[..., :3]))
        fig.paste(img.resize((w, h), Image.NEAREST) if up > 1 else img, (x, top))
        draw.text((x, top - int(size * 1.4)), f"{i + 1}  {title}", fill=INK, font=font)
        if i == answer:  # the query, in a box on the panel's top-left corner
            label = f"\u201c{query}\u201d"
            box = draw.textbbox((0, 0), label, font=font)
            pad = max(3, size // 4)
            x0, y0 = x + pad, top + pad
            draw.rectangle((x0, y0, x0 + box[2] - box[0] + 2 * pad, y0 + box[3] - box[1] + 2 * pad),
                           fill=(255, 255, 255), outline=HIGHLIGHT, width=max(1, size // 10))
            draw.text((x0 + pad - box[0], y0 + pad - box[1]), label, fill=HIGHLIGHT, font=font)
    if caption:
        draw.text((gap, top + h + int(size * 0.4)), caption, fill=(90, 90, 90), font=small)
    return fig


def _on_white(image, accumulation) -> np.ndarray:
    """A rendered channel image (premultiplied, black where nothing is) over a white background. [H, W, 3]"""
    return (image + (1.0 - accumulation)).clamp(0, 1).cpu().numpy()


def render_panels(config: Path, text: str, camera_index: int = 0) -> List[np.ndarray]:
    """The four panels from a trained run's training camera ``camera_index``, the query ``text`` asked."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.query.session import QuerySession

    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    model, dm = pipeline.model, pipeline.datamanager
    lacks = QuerySession.lacks(pipeline)
    if lacks:
        raise SystemExit(f"cannot make the figure: {lacks}")
    dm.cached_train  # the undistorted cameras
    if not 0 <= camera_index < len(dm.train_dataset):
        raise SystemExit(f"--camera-index {camera_index}: the run has {len(dm.train_dataset)} training cameras")
    cam = dm.train_dataset.cameras[camera_index : camera_index + 1].to(model.device)
    session = QuerySession.for_pipeline(pipeline)
    res = session.set_query(text)
    print(f"{text!r}: leaf {res.best_leaf} (score {res.best_score:.3f}), {int(res.selected.sum())} Gaussians")
    model.eval()
    with torch.no_grad():
        out = model.get_outputs_for_camera(cam)
    acc = out["accumulation"]

    def u8(x: np.ndarray) -> np.ndarray:
        return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)

    rgb = out["rgb"].clamp(0, 1).cpu().numpy()
    leaves = _on_white(out["fine_clusters"], acc)
    relevancy = _on_white(out["relevancy"] * acc, acc)  # the colour map where there are Gaussians, white elsewhere
    if "selection" in out:
        answer = highlight(rgb, out["selection"].clamp(0, 1).cpu().numpy(), out["selection_alpha"][..., 0].cpu().numpy())
    else:  # the selection is not in view from this camera
        answer = highlight(rgb, rgb, np.zeros(rgb.shape[:2]))
    session.clear()
    return [u8(rgb), u8(leaves), u8(relevancy), answer]


def train_synthetic(work: Path, width: int, height: int, device: str, views: int, seed: int) -> Path:
    """A synthetic scene trained with the demo's compressed schedule; returns the run's config.yml."""
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args
    from oig_nerfstudio.synthetic.config import SyntheticSceneConfig
    from oig_nerfstudio.synthetic.scene import make_synthetic_scene

    print(f"synthetic scene, {views} views at {width}x{height} -> {work / 'scene'}", flush=True)
    scene = make_synthetic_scene(SyntheticSceneConfig(output=work / "scene", width=width, height=height,
                                                      num_views=views, seed=seed, device=device, overwrite=True))
    print(f"ns-train openinsgaussian on {device} (the demo's compressed schedule)", flush=True)
    runs = work / "runs"
    return run_ns_train([*synthetic_args(scene, runs), "--machine.device-type", device.split(":")[0]], runs,
                        log=work / "ns-train.log")


def default_text(config: Path) -> str:
    """The query of a synthetic run: "green cylinder" when its scene has one, else its first object."""
    import yaml

    from oig_nerfstudio.synthetic.ground_truth import object_names

    cfg = yaml.load(Path(config).read_text(), Loader=yaml.Loader)
    names = list(object_names(Path(cfg.pipeline.datamanager.data)).values())
    if not names:
        raise SystemExit("the run's scene has no objects to ask for: pass --text")
    return "green cylinder" if "green cylinder" in names else names[0]


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figure.png"), help="the PNG to write")
    ap.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    ap.add_argument("--width", type=int, default=480, help="width of the synthetic views and of each panel")
    ap.add_argument("--height", type=int, default=360, help="height of the synthetic views and of each panel")
    ap.add_argument("--views", type=int, default=24, help="synthetic views")
    ap.add_argument("--seed", type=int, default=0, help="scene seed")
    ap.add_argument("--text", default=None, help='the query (default: "green cylinder" if the scene has one)')
    ap.add_argument("--camera-index", type=int, default=0, help="training camera of the panels")
    ap.add_argument("--upscale", type=int, default=0,
                    help=f"nearest-neighbour enlargement of the panels (0: enough for {MIN_PANEL_WIDTH} px wide panels)")
    ap.add_argument("--load-config", type=Path, default=None,
                    help="an existing run of a synthetic scene (its config.yml): no training")
    ap.add_argument("--work", type=Path, default=None, help="folder for the scene and the run (kept)")
    a = ap.parse_args(argv)
    if a.width < 8 or a.height < 8:
        raise SystemExit(f"--width {a.width} --height {a.height}: the synthetic views need at least 8x8 pixels")
    if a.load_config is not None and not a.load_config.is_file():
        raise SystemExit(f"--load-config {a.load_config} does not exist: give the config.yml of a trained run")
    if a.out.exists() and a.out.is_dir():
        raise SystemExit(f"--out {a.out} is a folder: give a .png file path")

    work = a.work or Path(tempfile.mkdtemp(prefix="oig-figure-"))
    try:
        if a.load_config is None:
            import torch

            device = a.device or ("cuda" if torch.cuda.is_available() else "cpu")
            config = train_synthetic(work, a.width, a.height, device, a.views, a.seed)
        else:
            config = a.load_config
        text = a.text or default_text(config)
        panels = render_panels(config, text, a.camera_index)
        caption = "A synthetic scene with stand-in embeddings (not CLIP features): what the method computes, not its quality"
        upscale = a.upscale if a.upscale > 0 else -(-MIN_PANEL_WIDTH // panels[0].shape[1])
        fig = compose_figure(panels, TITLES, text, caption, upscale=upscale)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        fig.save(a.out)
        print(f"wrote {a.out} ({fig.width}x{fig.height})")
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
