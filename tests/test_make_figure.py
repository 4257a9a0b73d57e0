"""The README's figure (docs/make_figure.py): the composing is checked on arrays; the whole command on the
trained SYNTHETIC tiny run."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "make_figure.py"


def _module():
    spec = importlib.util.spec_from_file_location("make_figure", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compose_figure_puts_the_panels_side_by_side_with_the_query_on_the_answer():
    fig_mod = _module()
    rng = np.random.default_rng(0)
    panels = [rng.integers(0, 200, size=(30, 40, 3), dtype=np.uint8) for _ in range(4)]
    fig = fig_mod.compose_figure(panels, fig_mod.TITLES, "green cylinder", "a caption", upscale=3)
    arr = np.asarray(fig)
    w = 3 * 40
    gap = max(6, w // 40)
    assert fig.width == 4 * w + 5 * gap and fig.height > 3 * 30
    red = np.all(arr == fig_mod.HIGHLIGHT, axis=-1)
    cols = np.nonzero(red.any(0))[0]
    assert cols.size and cols.min() >= gap + 3 * (w + gap)  # the query's box is on the last panel only
    with pytest.raises(ValueError, match="one title per panel"):
        fig_mod.compose_figure(panels, fig_mod.TITLES[:3], "x")


def test_highlight_keeps_the_answer_dims_the_rest_and_outlines_it():
    fig_mod = _module()
    scene, selection = np.zeros((20, 20, 3)), np.zeros((20, 20, 3))
    scene[..., 2] = 1.0  # a blue scene
    selection[..., 1] = 1.0  # the selection rendered alone: green
    alpha = np.zeros((20, 20))
    alpha[5:10, 5:10] = 1.0
    img = fig_mod.highlight(scene, selection, alpha, outline=1)
    assert (img[5:10, 5:10] == [0, 255, 0]).all()
    assert (img[4, 5:10] == fig_mod.HIGHLIGHT).all() and (img[5:10, 10] == fig_mod.HIGHLIGHT).all()
    far = img[15, 15].astype(int)
    assert far[0] == far[1] == far[2] > 150  # grey and light


def test_the_command_draws_a_trained_run(trained_run, tmp_path):
    out = tmp_path / "figure.png"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--load-config", str(trained_run), "--out", str(out),
                           "--text", "purple egg"], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    from PIL import Image

    fig = np.asarray(Image.open(out).convert("RGB"))
    assert fig.shape[1] > 4 * 240 and "'purple egg': leaf" in proc.stdout
    assert np.all(fig == _module().HIGHLIGHT, axis=-1).sum() > 20  # the outline and the query's box
