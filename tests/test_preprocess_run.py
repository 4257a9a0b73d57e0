"""Tests of oig_nerfstudio.preprocess.run (preprocess_images) and, through it, of the per-image
steps of oig_nerfstudio.preprocess.per_image.

One end-to-end run uses the real architectures with random weights (SAM vit_b, open_clip
convnext_base_w) on one small image; the rest use the tiny SAM of test_sam_masks.py.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from oig_nerfstudio.preprocess import per_image, run
from oig_nerfstudio.preprocess.clip_features import load_clip
from oig_nerfstudio.preprocess.feature_cache import CacheWarning
from oig_nerfstudio.preprocess.per_image import PreprocessConfig, PreprocessModels, downscale_image
from oig_nerfstudio.preprocess.run import preprocess_images
from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig, SamMaskGenerator

from test_sam_masks import make_image, tiny_bump_sam  # noqa: E402 (pytest puts tests/ on sys.path)

SMALL_SAM = SamMaskConfig(points_per_side=3, crop_n_layers=0, min_mask_region_area=30)
SMALL_CLIP = "convnext_tiny"  # 224 px, 1024-D: a cheaper ConvNeXt for the tests of the plumbing


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """SAM vit_b + convnext_base_w (random weights) on one 64 x 80 image: the one real SAM pass."""
    cache_dir = tmp_path_factory.mktemp("real") / "oig_cache"
    config = PreprocessConfig(
        sam_model_type="vit_b",
        sam=SamMaskConfig(points_per_side=4, crop_n_layers=0, pred_iou_thresh=0.0, stability_score_thresh=0.0),
        random_weights=True,
        device="cpu",
    )
    image = make_image(64, 80, seed=5)
    start = time.perf_counter()
    out = preprocess_images([torch.from_numpy(image)], ["frame_00001.jpg"], config, cache_dir)
    return config, image, cache_dir, out, time.perf_counter() - start


@pytest.fixture(scope="module")
def models(one_torch_thread):
    return PreprocessModels(
        sam=SamMaskGenerator(tiny_bump_sam(), SMALL_SAM),
        clip=load_clip(SMALL_CLIP, device="cpu", random_weights=True),
    )


def _config(**kwargs) -> PreprocessConfig:
    settings = dict(sam_model_type="vit_b", sam=SMALL_SAM, clip_model=SMALL_CLIP, random_weights=True, device="cpu")
    settings.update(kwargs)
    return PreprocessConfig(**settings)


@pytest.mark.slow
def test_real_architectures_end_to_end(real_run, monkeypatch):
    config, image, cache_dir, (feats,), _ = real_run
    assert feats.name == "frame_00001.jpg" and not feats.from_cache
    assert feats.mask_map.dtype == torch.int32 and feats.preprocess_size == (64, 80) == feats.image_size
    n = feats.num_masks
    assert n >= 1
    assert int(feats.mask_map.min()) >= -1 and int(feats.mask_map.max()) == n - 1
    assert torch.unique(feats.mask_map[feats.mask_map >= 0]).numel() == n  # every mask owns pixels
    for f in (feats.local, feats.context):
        assert f.shape == (n, 640) and f.dtype == torch.float32
        torch.testing.assert_close(f.norm(dim=1), torch.ones(n))
    assert len(list(cache_dir.glob("*.npz"))) == 1

    def no_models(*args, **kwargs):
        raise AssertionError("a full cache must not build any model")

    monkeypatch.setattr(run, "load_models", no_models)
    (again,) = preprocess_images([image], ["frame_00001.jpg"], config, cache_dir)
    assert again.from_cache
    for name in ("mask_map", "local", "context", "scores"):
        assert torch.equal(getattr(again, name), getattr(feats, name))


def test_alpha_endpoints_and_fusion(models, tmp_path):
    (feats,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models)
    assert feats.num_masks >= 2
    torch.testing.assert_close(feats.fused(0.0), feats.local)
    torch.testing.assert_close(feats.fused(1.0), feats.context)
    mixed = feats.fused(0.2)
    torch.testing.assert_close(mixed, torch.nn.functional.normalize(0.2 * feats.context + 0.8 * feats.local, dim=-1))


def test_context_only_mode_then_local(models, tmp_path):
    cfg = _config(compute_local=False)
    (feats,) = preprocess_images([make_image()], ["a"], cfg, tmp_path, models=models)
    assert feats.local is None and feats.context.shape[0] == feats.num_masks
    feats.fused(1.0)
    with pytest.raises(ValueError, match="compute_local=True"):
        feats.fused(0.2)
    with pytest.warns(CacheWarning, match="no local features"):
        (full,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models)
    assert full.local is not None and not full.from_cache
    torch.testing.assert_close(full.context, feats.context)


def test_image_without_masks(models, tmp_path):
    cfg = _config(sam=dataclasses.replace(SMALL_SAM, pred_iou_thresh=1.5))
    gen = PreprocessModels(sam=SamMaskGenerator(models.sam.model, cfg.sam), clip=models.clip)
    (feats,) = preprocess_images([make_image()], ["blank"], cfg, tmp_path, models=gen)
    assert feats.num_masks == 0 and bool((feats.mask_map == -1).all())
    assert feats.local.shape == (0, 1024) and feats.context.shape == (0, 1024)
    assert feats.fused(0.2).shape == (0, 1024)
    (cached,) = preprocess_images([make_image()], ["blank"], cfg, tmp_path, models=gen)
    assert cached.from_cache and cached.num_masks == 0


def test_given_masks_skip_sam(models, tmp_path):
    clip_only = PreprocessModels(sam=None, clip=models.clip)
    given = -np.ones((90, 120), dtype=np.int64)
    given[10:40, 10:50] = 3
    given[50:80, 60:110] = 7  # ids 0-2 and 4-6 own no pixel: dropped, the rest renumbered
    (feats,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=clip_only, masks=[given])
    assert feats.num_masks == 2 and torch.equal(feats.scores, torch.ones(2))
    expected = torch.from_numpy(np.where(given == 3, 0, np.where(given == 7, 1, -1))).int()
    assert torch.equal(feats.mask_map, expected)
    assert feats.local.shape == feats.context.shape == (2, 1024)
    with pytest.warns(CacheWarning, match="other settings"):  # SAM results and given masks: other keys
        (from_sam,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models)
    assert not from_sam.from_cache
    with pytest.raises(ValueError, match="same frame and resolution"):
        preprocess_images([make_image()], ["a"], _config(), None, models=clip_only, masks=[given[:10]])


def test_sam_with_given_masks_runs_sam_and_keeps_the_given_masks(models, monkeypatch):
    """The benchmarks' full-cost mode: SAM runs on every image, its masks are dropped, the entry equals
    the given-mask one (same cache key), and without a SAM generator the mode says what to do."""
    calls = []
    original = SamMaskGenerator.masks_for_level
    monkeypatch.setattr(SamMaskGenerator, "masks_for_level",
                        lambda self, image, level: calls.append(image.shape) or original(self, image, level))
    given = -np.ones((90, 120), dtype=np.int64)
    given[10:40, 10:50] = 3
    (plain,) = preprocess_images([make_image()], ["a"], _config(), None, models=models, masks=[given])
    assert calls == []
    (full,) = preprocess_images([make_image()], ["a"], _config(sam_with_given_masks=True), None, models=models,
                                masks=[given])
    assert len(calls) == 1
    assert torch.equal(full.mask_map, plain.mask_map) and torch.equal(full.local, plain.local)
    assert per_image.cache_settings(_config(sam_with_given_masks=True)) == per_image.cache_settings(_config())
    assert per_image.needs_sam(_config(sam_with_given_masks=True), given_masks=True)
    assert not per_image.needs_sam(_config(), given_masks=True) and per_image.needs_sam(_config(), given_masks=False)
    with pytest.raises(ValueError, match="SAM generator"):
        preprocess_images([make_image()], ["a"], _config(sam_with_given_masks=True), None,
                          models=PreprocessModels(sam=None, clip=models.clip), masks=[given])


def test_out_of_memory_names_the_image_and_keeps_the_finished_ones(models, tmp_path, monkeypatch):
    """CUDA out of memory is simulated on the CPU in the context features of the second image:
    preprocessing stops with an error that names that image and the settings that use less
    memory; the first image is cached, and a re-run (memory back) resumes with the second."""
    real = per_image.context_features
    calls = []

    def small_card(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(per_image, "context_features", small_card)
    images, names = [make_image(), make_image()[:, ::-1].copy()], ["first.jpg", "second.jpg"]
    with pytest.raises(torch.cuda.OutOfMemoryError) as caught:
        preprocess_images(images, names, _config(), tmp_path, models=models, progress=False)
    said = str(caught.value)
    assert "'second.jpg'" in said and "re-run resumes" in said
    assert "--pipeline.datamanager.preprocess.: lower max-height (now 1080)" in said
    assert "sam-model-type (now vit_b)" in said and "CUDA said: CUDA out of memory (simulated)" in said
    calls.clear()
    with pytest.raises(torch.cuda.OutOfMemoryError, match="nothing is cached"):
        preprocess_images(images, names, _config(), None, models=models, progress=False)
    first, second = preprocess_images(images, names, _config(), tmp_path, models=models, progress=False)
    assert first.from_cache and not second.from_cache


def test_downscaling_and_resizing_back(models, tmp_path):
    (feats,) = preprocess_images([make_image()], ["a"], _config(max_height=45), None, models=models)
    assert feats.image_size == (90, 120) and feats.preprocess_size == (45, 60)
    assert feats.mask_map_at(90, 120).shape == (90, 120)
    assert downscale_image(np.zeros((1920, 1080, 3), np.uint8), 1080).shape == (1080, 607, 3)
    assert downscale_image(np.zeros((700, 900, 3), np.uint8), 1080).shape == (700, 900, 3)


def test_interrupted_run_resumes(models, tmp_path, monkeypatch):
    images = [make_image(seed=1), make_image(seed=2)]
    real = per_image.compute_image_features
    calls = []

    def dies_on_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("interrupted")
        return real(*args, **kwargs)

    monkeypatch.setattr(per_image, "compute_image_features", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        preprocess_images(images, ["one", "two"], _config(), tmp_path, models=models, progress=False)
    monkeypatch.setattr(per_image, "compute_image_features", real)
    first, second = preprocess_images(images, ["one", "two"], _config(), tmp_path, models=models, progress=False)
    assert first.from_cache and not second.from_cache


def test_truncated_entry_is_recomputed_with_a_warning(models, tmp_path):
    (first,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models, progress=False)
    (entry,) = tmp_path.glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:100])
    with pytest.warns(CacheWarning, match="unreadable"):
        (again,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models, progress=False)
    assert not again.from_cache and torch.equal(again.mask_map, first.mask_map)
    (third,) = preprocess_images([make_image()], ["a"], _config(), tmp_path, models=models, progress=False)
    assert third.from_cache


def test_input_validation(models):
    with pytest.raises(ValueError, match="one name per image"):
        preprocess_images([make_image()], ["a", "b"], _config(), None, models=models)
    with pytest.raises(ValueError, match="unique"):
        preprocess_images([make_image(), make_image()], ["a", "a"], _config(), None, models=models)
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        preprocess_images([np.zeros((5, 5), np.uint8)], ["a"], _config(), None, models=models)
    with pytest.raises(ValueError, match="other mask settings"):  # prebuilt models must fit the config
        preprocess_images([make_image()], ["a"], _config(sam=SamMaskConfig()), None, models=models)
    with pytest.raises(ValueError, match="clip_model"):
        preprocess_images([make_image()], ["a"], _config(clip_model="convnext_base_w"), None, models=models)
    with pytest.raises(ValueError, match="runs in float32 but config.clip_precision gives bfloat16"):
        preprocess_images([make_image()], ["a"], _config(clip_precision="bfloat16"), None, models=models)
    floats = make_image().astype(np.float32) / 255.0  # float images in [0, 1] are accepted
    assert per_image.to_uint8_rgb(floats).dtype == np.uint8


def test_a_given_int32_map_is_used_as_it_is_and_other_maps_are_converted():
    ids = np.full((4, 5), -1, dtype=np.int32)
    ids[1:3, 1:4] = 2
    assert per_image.to_mask_map(ids, (4, 5)) is ids  # no copy of each view's map
    for other in (ids.astype(np.int64), ids.astype(np.int16), torch.from_numpy(ids)):
        got = per_image.to_mask_map(other, (4, 5))
        assert got.dtype == np.int32 and np.array_equal(got, ids)
    frozen = ids.copy()
    frozen.flags.writeable = False  # read-only (a memory-mapped file): copied, so torch.from_numpy may take it
    got = per_image.to_mask_map(frozen, (4, 5))
    assert got is not frozen and got.flags.writeable and np.array_equal(got, ids)
    with pytest.raises(ValueError, match="like its image"):
        per_image.to_mask_map(ids, (5, 4))
    with pytest.raises(ValueError, match="integer ids"):
        per_image.to_mask_map(ids.astype(np.float32), (4, 5))
    with pytest.raises(ValueError, match=">= -1"):
        per_image.to_mask_map(ids - 1, (4, 5))


def test_importing_is_cheap():
    code = (
        "import sys, oig_nerfstudio.preprocess.run, oig_nerfstudio.preprocess.weights, "
        "oig_nerfstudio.data.langsplat_io, oig_nerfstudio.preprocess.feature_cache;"
        "heavy = [m for m in ('open_clip', 'segment_anything', 'timm', 'cv2', 'rich') if m in sys.modules];"
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True)



# ---- several processes sharing one cache folder -----------------------------------------------------
SHARED_WORKER = r"""
import json, os, sys, time
from pathlib import Path
import numpy as np
from oig_nerfstudio.preprocess import run
from oig_nerfstudio.preprocess.feature_cache import CacheEntry
from oig_nerfstudio.preprocess.per_image import PreprocessConfig, PreprocessModels

cache_dir, log, ready, n = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])

def counted_compute(image, config, models, settings, start, mask_map=None):
    with open(log, "a") as f:
        f.write(f"{os.getpid()} {int(image[0, 0, 0])}\n")
    time.sleep(0.2)
    h, w = image.shape[:2]
    ids = np.zeros((h, w), np.int32)
    ids[:, w // 2:] = 1
    feats = np.eye(2, 8, dtype=np.float32)
    return CacheEntry(mask_map=ids, local=feats, context=feats[::-1].copy(), scores=np.ones(2, np.float32))

run.compute_entry = counted_compute
run.load_models = lambda *args, **kwargs: PreprocessModels(sam=None, clip=None)
run.check_models_match = lambda *args, **kwargs: None
ready.mkdir(exist_ok=True)
(ready / str(os.getpid())).touch()
deadline = time.time() + 120
while len(list(ready.iterdir())) < 2 and time.time() < deadline:  # start together
    time.sleep(0.02)
images = [np.full((12, 16, 3), 10 * i, np.uint8) for i in range(n)]
config = PreprocessConfig(random_weights=True, device="cpu", num_workers=1)
out = run.preprocess_images(images, [f"img_{i}.png" for i in range(n)], config, cache_dir, device="cpu",
                            progress=False, wait_timeout=60)
print(json.dumps([[f.name, f.num_masks] for f in out]))
"""


@pytest.mark.slow
def test_two_processes_on_one_cache_compute_each_entry_once(tmp_path):
    import json

    script = tmp_path / "worker.py"
    script.write_text(SHARED_WORKER)
    log, n = tmp_path / "computed.txt", 8
    args = [sys.executable, str(script), str(tmp_path / "oig_cache"), str(log), str(tmp_path / "ready"), str(n)]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
        assert json.loads(out.strip().splitlines()[-1]) == [[f"img_{i}.png", 2] for i in range(n)]
    computed = [int(line.split()[1]) // 10 for line in log.read_text().splitlines()]
    assert sorted(computed) == list(range(n))  # every image once, by one of the two
    assert not list((tmp_path / "oig_cache").glob(".*.lock"))  # every lock released


def _fake_compute(calls):
    def compute(image, config, models, settings, start, mask_map=None):
        calls.append(int(image[0, 0, 0]))
        h, w = image.shape[:2]
        feats = np.eye(1, 8, dtype=np.float32)
        return per_image.CacheEntry(mask_map=np.zeros((h, w), np.int32), local=feats, context=feats,
                                    scores=np.ones(1, np.float32))
    return compute


@pytest.fixture
def counted(monkeypatch):
    """compute_entry replaced by a cheap one that records the images it computes (no models)."""
    calls = []
    monkeypatch.setattr(run, "compute_entry", _fake_compute(calls))
    monkeypatch.setattr(run, "load_models", lambda *args, **kwargs: PreprocessModels(sam=None, clip=None))
    monkeypatch.setattr(run, "check_models_match", lambda *args, **kwargs: None)
    return calls


def test_locks_of_a_dead_process_are_taken_over(tmp_path, counted):
    import json
    import socket
    import warnings

    from oig_nerfstudio.preprocess.feature_cache import FeatureCache

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    cache = FeatureCache(tmp_path)
    names = ["a.png", "b.png"]
    for name in names:  # a training that was killed while it held these entries
        cache.lock_path(name).write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname()}))
    images = [np.full((12, 16, 3), v, np.uint8) for v in (10, 20)]
    config = PreprocessConfig(random_weights=True, device="cpu", num_workers=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)  # taken over at once, not after a wait that times out
        out = preprocess_images(images, names, config, tmp_path, device="cpu", progress=False, wait_timeout=60)
    assert [f.name for f in out] == names and sorted(counted) == [10, 20]
    assert not list(tmp_path.glob(".*.lock"))


def test_a_live_holder_is_waited_for_and_a_hung_one_taken_over(tmp_path, counted, monkeypatch):
    import threading

    from oig_nerfstudio.preprocess.feature_cache import FeatureCache

    config = PreprocessConfig(random_weights=True, device="cpu", num_workers=1)
    image = np.full((12, 16, 3), 30, np.uint8)
    other = FeatureCache(tmp_path)  # "another process" (this one: its pid lives)
    lock = other.try_lock("c.png")

    def finish_later():  # the holder saves the entry, then lets go
        time.sleep(0.5)
        run.preprocess_images([image], ["c.png"], config, tmp_path / "scratch", device="cpu", progress=False)
        (done,) = (tmp_path / "scratch").glob("*.npz")
        other.cache_dir.joinpath(other.path_for("c.png").name).write_bytes(done.read_bytes())
        other.release(lock)

    holder = threading.Thread(target=finish_later)
    holder.start()
    (feats,) = preprocess_images([image], ["c.png"], config, tmp_path, device="cpu", progress=False, wait_timeout=60)
    holder.join()
    assert feats.from_cache and counted == [30]  # computed once, by the holder (into its scratch cache)

    counted.clear()
    stuck = other.try_lock("d.png")  # held and refreshed, but its entry never comes
    assert stuck is not None
    with pytest.warns(CacheWarning, match="made no progress"):
        (feats,) = preprocess_images([np.full((12, 16, 3), 40, np.uint8)], ["d.png"], config, tmp_path,
                                     device="cpu", progress=False, wait_timeout=0.5)
    assert not feats.from_cache and counted == [40]
    other.release(stuck)


def test_a_stop_ends_the_wait_for_another_holder(tmp_path, counted):
    """Waiting for an entry another live process holds ends with PreprocessingStopped once the stop is set (a
    background thread at the interpreter's exit), instead of waiting out the holder."""
    import threading

    from oig_nerfstudio.preprocess.feature_cache import FeatureCache
    from oig_nerfstudio.preprocess.run import PreprocessingStopped

    config = PreprocessConfig(random_weights=True, device="cpu", num_workers=1)
    other = FeatureCache(tmp_path)
    held = other.try_lock("e.png")
    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    t0 = time.monotonic()
    with pytest.raises(PreprocessingStopped, match="e.png"):
        preprocess_images([np.full((12, 16, 3), 50, np.uint8)], ["e.png"], config, tmp_path, device="cpu",
                          progress=False, wait_timeout=600, stop=stop)
    assert time.monotonic() - t0 < 60 and counted == []
    other.release(held)
