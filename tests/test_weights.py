"""Tests of oig_nerfstudio.preprocess.weights: where the SAM and CLIP weight files are looked up, and
the one clear error (naming every missing file and where to get it) when they are missing."""

from __future__ import annotations


import pytest

from oig_nerfstudio.preprocess.per_image import PreprocessConfig, load_models
from oig_nerfstudio.preprocess.weights import (
    WeightsNotFoundError,
    check_weights,
    resolve_clip_weights,
    resolve_sam_checkpoint,
)


@pytest.fixture
def no_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("OIG_WEIGHTS_DIR", str(tmp_path / "weights"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return tmp_path


def test_missing_weights_fail_fast_with_one_clear_error(no_weights):
    """Missing SAM and CLIP weights: one error naming both files and where to get them, raised before any
    model is built (so before any download attempt)."""
    with pytest.raises(WeightsNotFoundError) as err:
        check_weights(PreprocessConfig())
    message = str(err.value)
    assert "sam_vit_h_4b8939.pth" in message
    assert "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth" in message
    assert "OIG_WEIGHTS_DIR" in message
    assert "laion/CLIP-convnext_base_w-laion2B-s13B-b82K-augreg" in message
    assert "open_clip_model.safetensors" in message
    with pytest.raises(WeightsNotFoundError):
        load_models(PreprocessConfig(device="cpu"))


def test_weights_are_found_where_documented(no_weights):
    (no_weights / "weights").mkdir()
    sam_file = no_weights / "weights" / "sam_vit_b_01ec64.pth"
    sam_file.write_bytes(b"x")
    assert resolve_sam_checkpoint("vit_b") == sam_file
    explicit = no_weights / "mine.pth"
    explicit.write_bytes(b"x")
    assert resolve_sam_checkpoint("vit_h", explicit) == explicit
    with pytest.raises(WeightsNotFoundError, match="does not exist"):
        resolve_sam_checkpoint("vit_h", no_weights / "absent.pth")
    # A Hugging Face hub cache holding the open_clip weights is found without any network.
    repo = no_weights / "hub" / "models--laion--CLIP-convnext_base_w-laion2B-s13B-b82K-augreg"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("abc123")
    (repo / "snapshots" / "abc123").mkdir(parents=True)
    weights = repo / "snapshots" / "abc123" / "open_clip_model.safetensors"
    weights.write_bytes(b"x")
    found = resolve_clip_weights("convnext_base_w", "laion2b_s13b_b82k_augreg")
    assert found.path == weights
    check_weights(PreprocessConfig(sam_model_type="vit_b"))  # everything present: no error
    with pytest.raises(WeightsNotFoundError, match="no pretrained tag"):
        resolve_clip_weights("convnext_base_w", "no_such_tag")
    check_weights(PreprocessConfig(random_weights=True))  # random weights need no files
