"""Images must decode before training (data/image_check.py): damaged files named, good ones remembered."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from oig_nerfstudio.data import image_check
from oig_nerfstudio.data.image_check import DamagedImagesError, check_images_decode, decode_problem


def _png(path, seed=0, mode="RGB"):
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, size=(32, 40, 3), dtype=np.uint8)
    Image.fromarray(arr).convert(mode).save(path)
    return path


def _truncate(path, keep=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_a_truncated_png_is_named_with_what_to_do(tmp_path):
    good = [_png(tmp_path / f"good_{i}.png", i) for i in range(3)]
    bad = _png(tmp_path / "bad.png", 9)
    _truncate(bad)
    assert decode_problem(good[0]) is None
    assert "truncated" in decode_problem(bad) or "OSError" in decode_problem(bad)
    with pytest.raises(DamagedImagesError) as err:
        check_images_decode(good + [bad], tmp_path / "cache.json", workers=2, progress=False)
    text = str(err.value)
    assert "1 image(s) cannot be used" in text and str(bad) in text and "good_0" not in text
    assert "intact copy" in text and "remove its frame" in text


def test_not_an_image_and_two_channels_are_refused(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not a picture")
    grey_alpha = _png(tmp_path / "la.png", mode="LA")
    assert decode_problem(text) is not None
    assert "two channels" in decode_problem(grey_alpha)
    assert decode_problem(_png(tmp_path / "grey.png", mode="L")) is None  # one channel: nerfstudio repeats it


def test_good_images_are_remembered_by_size_and_mtime(tmp_path, monkeypatch):
    paths = [_png(tmp_path / f"im_{i}.png", i) for i in range(4)]
    cache = tmp_path / "oig_cache" / "decoded_images.json"
    assert check_images_decode(paths, cache, progress=False) == 4
    assert json.loads(cache.read_text())["version"] == image_check.CACHE_VERSION
    calls = []
    real = image_check.decode_problem
    monkeypatch.setattr(image_check, "decode_problem", lambda p: calls.append(p) or real(p))
    assert check_images_decode(paths, cache, progress=False) == 0 and calls == []  # the second run decodes nothing
    os.utime(paths[1], ns=(paths[1].stat().st_atime_ns, paths[1].stat().st_mtime_ns + 10**9))
    _truncate(paths[2])  # changed size (and mtime): checked again, and found damaged
    with pytest.raises(DamagedImagesError, match="im_2.png"):
        check_images_decode(paths, cache, progress=False)
    assert sorted(p.name for p in calls) == ["im_1.png", "im_2.png"]
    remembered = json.loads(cache.read_text())["images"]
    assert str(paths[1].resolve()) in remembered and str(paths[2].resolve()) not in remembered


def test_a_read_only_cache_folder_still_checks(tmp_path):
    paths = [_png(tmp_path / "a.png")]
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        assert check_images_decode(paths, ro / "oig_cache" / "decoded_images.json", progress=False) == 1
        assert check_images_decode(paths, ro / "oig_cache" / "decoded_images.json", progress=False) == 1
    finally:
        ro.chmod(0o700)


def test_the_dataparser_names_a_damaged_image(tiny_scene, tmp_path):
    import shutil

    from oig_nerfstudio.data.dataparser import OIGDataParserConfig, SceneDataError

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("oig_cache"))
    _truncate(scene / "images" / "frame_00003.png", keep=0.5)
    said = []
    for split in ("train", "val"):  # the frame is in one of the splits
        try:
            OIGDataParserConfig(data=scene).setup().get_dataparser_outputs(split)
        except SceneDataError as err:
            said.append(str(err))
    assert len(said) == 1 and "frame_00003.png" in said[0], said
    assert (scene / "oig_cache" / "decoded_images.json").exists()  # the good ones are remembered
