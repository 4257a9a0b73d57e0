"""Tests of oig_nerfstudio.preprocess.sharded: preprocessing sharded over spawned workers (CPU).

Cheap on purpose: given masks (SAM is neither built nor run), random-weight ``convnext_tiny`` CLIP,
six 48 x 64 images. Each sharded run spawns two workers, which re-import torch and open_clip
(the slow part of each run); there are four such runs.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from oig_nerfstudio.preprocess import run, sharded
from oig_nerfstudio.preprocess.feature_cache import FeatureCache, image_digest, make_key
from oig_nerfstudio.preprocess.per_image import PreprocessConfig, PreprocessModels, cache_settings
from oig_nerfstudio.preprocess.run import preprocess_images
from oig_nerfstudio.preprocess.sharded import FAULT_ENV, plan_workers, resolve_num_workers

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the reference run: one thread, like each worker here

NAMES = [f"frame_{i:05d}.jpg" for i in range(6)]


def _image(seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).random((48, 64, 3)) * 255).astype(np.uint8)


def _masks(seed: int) -> np.ndarray:
    """A few rectangles with ids that vary per image (some ids own no pixel: renumbered)."""
    rng = np.random.default_rng(100 + seed)
    m = -np.ones((48, 64), dtype=np.int64)
    for k in range(2 + seed % 3):
        y, x = rng.integers(0, 36), rng.integers(0, 50)
        m[y : y + 12, x : x + 14] = 2 * k + seed % 2
    return m


IMAGES = [_image(i) for i in range(len(NAMES))]
MASKS = [_masks(i) for i in range(len(NAMES))]


def _config(**kwargs) -> PreprocessConfig:
    settings = dict(sam_model_type="vit_b", clip_model="convnext_tiny", random_weights=True, device="cpu")
    settings.update(kwargs)
    return PreprocessConfig(**settings)


def _run(cache_dir, workers: int, images=IMAGES, names=NAMES, masks=MASKS, **kwargs):
    return preprocess_images(images, names, _config(num_workers=workers, **kwargs), cache_dir, progress=False, masks=masks)


def _entries(cache_dir):
    """{image name: cache entry} of every image of NAMES present in a cache folder."""
    cache = FeatureCache(cache_dir)
    settings = dict(cache_settings(_config()), mask_source="given")
    out = {}
    for image, mask, name in zip(IMAGES, MASKS, NAMES):
        key = make_key(image_digest(image) + image_digest(mask.astype(np.int32)), settings)
        found = cache.lookup(name, key, need_local=True, need_context=True)
        if found.status == "hit":
            out[name] = found.entry
    return out


def _assert_same_features(a, b):
    # Exactly equal, not merely to float16 rounding: on two cores each worker runs torch on one
    # thread, like the reference run, and both store float16. (For these images 1 and 2 threads gave
    # bit-identical float32 features too, but other thread counts or CPUs need not.)
    assert a.name == b.name and a.image_size == b.image_size
    for field in ("mask_map", "scores", "local", "context"):
        assert torch.equal(getattr(a, field), getattr(b, field)), f"{a.name}: {field} differs"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The one-worker (in-process) run: the results every sharded run must reproduce."""
    cache_dir = tmp_path_factory.mktemp("one_worker")
    return cache_dir, _run(cache_dir, 1)


@pytest.mark.slow
def test_two_workers_make_the_same_cache_as_one(reference, tmp_path):
    ref_dir, ref = reference
    out = _run(tmp_path, 2)
    assert [f.name for f in out] == NAMES and not any(f.from_cache for f in out)
    for a, b in zip(out, ref):
        _assert_same_features(a, b)
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == sorted(p.name for p in ref_dir.glob("*.npz"))
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    mine, theirs = _entries(tmp_path), _entries(ref_dir)
    assert sorted(mine) == sorted(theirs) == sorted(NAMES)
    for name in NAMES:
        a, b = mine[name], theirs[name]
        for field in ("mask_map", "scores", "local", "context"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name}: {field}")
        drop = {"elapsed_s"}  # the only meta that differs: time since the run (worker) started
        assert {k: v for k, v in a.meta.items() if k not in drop} == {k: v for k, v in b.meta.items() if k not in drop}


@pytest.mark.slow
def test_killed_worker_then_rerun_computes_only_the_missing(reference, tmp_path, monkeypatch):
    _, ref = reference
    monkeypatch.setenv(FAULT_ENV, "1:1")  # worker 1 (images 1, 3, 5) dies by SIGKILL after saving one
    with pytest.raises(RuntimeError) as err:
        _run(tmp_path, 2)
    message = str(err.value)
    assert "worker 1 (cpu) was killed by signal SIGKILL" in message
    assert "4 of the 6 images to compute are done and cached, 2 missing" in message
    assert "'frame_00003.jpg', 'frame_00005.jpg'" in message and "running again computes only the missing" in message
    assert "worker 0" not in message  # the survivor finished its whole shard
    done = _entries(tmp_path)
    assert sorted(done) == [NAMES[i] for i in (0, 1, 2, 4)]
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}

    monkeypatch.delenv(FAULT_ENV)
    out = _run(tmp_path, 2)
    assert [f.from_cache for f in out] == [True, True, True, False, True, False]
    for a, b in zip(out, ref):
        _assert_same_features(a, b)
    after = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    assert {k: after[k] for k in before} == before  # finished entries were not rewritten
    assert len(after) == len(NAMES)


@pytest.mark.slow
def test_a_worker_that_raises_reports_its_error(tmp_path):
    # An unknown CLIP model passes every check of the parent and fails in the workers' load_models:
    # a real error raised inside the workers (the hook's ":raise" mode is tested without spawning).
    with pytest.raises(RuntimeError) as err:
        _run(tmp_path, 2, images=IMAGES[:2], names=NAMES[:2], masks=MASKS[:2], clip_model="no_such_clip_model")
    message = str(err.value)
    assert "worker 0 (cpu) exited with code 1" in message and "worker 1 (cpu) exited with code 1" in message
    assert "0 of the 2 images to compute are done and cached, 2 missing" in message
    assert "worker 1 error:\nTraceback" in message and "no_such_clip_model" in message
    assert not list(tmp_path.glob("*.npz"))


@pytest.mark.slow
def test_a_worker_out_of_gpu_memory_names_its_image(tmp_path, monkeypatch):
    """Worker 1 runs out of GPU memory (simulated on the CPU) on its second image: the error names
    that image and the settings that use less memory; what the workers finished is cached."""
    monkeypatch.setenv(FAULT_ENV, "1:1:oom")  # worker 1 has images 1 and 3: 3 fails
    with pytest.raises(RuntimeError) as err:
        _run(tmp_path, 2, images=IMAGES[:4], names=NAMES[:4], masks=MASKS[:4])
    message = str(err.value)
    assert "3 of the 4 images to compute are done and cached, 1 missing" in message
    assert "preprocessing image 'frame_00003.jpg' ran out of GPU memory" in message
    assert "max-height (now 1080)" in message and "worker 0" not in message
    assert sorted(_entries(tmp_path)) == [NAMES[i] for i in (0, 1, 2)]


def test_fault_hook_modes(monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "1:2:raise")
    sharded._fault_hook(0)(2)  # other rank: nothing
    hook = sharded._fault_hook(1)
    hook(1)  # not yet
    with pytest.raises(RuntimeError, match="worker 1 raises after 2 images"):
        hook(2)
    hook(2, computing=True)  # only the oom mode fires while an image is computed
    monkeypatch.setenv(FAULT_ENV, "1:2:oom")
    hook = sharded._fault_hook(1)
    hook(2)
    with pytest.raises(torch.cuda.OutOfMemoryError, match="simulated in worker 1"):
        hook(2, computing=True)
    monkeypatch.setenv(FAULT_ENV, "one:2")
    with pytest.raises(ValueError, match="RANK:N"):
        sharded._fault_hook(1)
    monkeypatch.delenv(FAULT_ENV)
    sharded._fault_hook(1)(0)
    sharded._fault_hook(1)(0, computing=True)


def test_too_small_shared_memory_fails_first(monkeypatch):
    import os
    import shutil
    from types import SimpleNamespace

    monkeypatch.setattr(os.path, "isdir", lambda path: True)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: SimpleNamespace(total=64 << 20, used=0, free=64 << 20))
    with pytest.raises(RuntimeError, match="needs 100 MiB there but only 64 MiB is free.*--shm-size"):
        sharded._check_shared_memory(100 << 20)
    sharded._check_shared_memory(10 << 20)


def test_one_worker_stays_in_process(tmp_path, monkeypatch):
    def no_sharding(*args, **kwargs):
        raise AssertionError("one worker must take the in-process path")

    monkeypatch.setattr(run, "run_sharded", no_sharding)
    for workers in (1, 0):  # 0 on a machine without CUDA: one worker
        out = _run(tmp_path / str(workers), workers, images=IMAGES[:2], names=NAMES[:2], masks=MASKS[:2])
        assert len(out) == 2 and not any(f.from_cache for f in out)


def test_worker_count_resolution(monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_num_workers(0, cpu) == 1 and resolve_num_workers(3, cpu) == 3
    with pytest.raises(ValueError, match=">= 0"):
        resolve_num_workers(-1, cpu)
    assert plan_workers(_config(num_workers=0), None, 10, has_cache=True, has_models=False) == 1
    assert plan_workers(_config(num_workers=4), None, 3, has_cache=True, has_models=False) == 3  # no idle worker
    assert plan_workers(_config(num_workers=4), None, 1, has_cache=True, has_models=False) == 1
    with pytest.raises(ValueError, match="cache folder"):
        plan_workers(_config(num_workers=2), None, 10, has_cache=False, has_models=False)
    with pytest.raises(ValueError, match="prebuilt models"):
        plan_workers(_config(num_workers=2), None, 10, has_cache=True, has_models=True)
    with pytest.raises(ValueError, match="prebuilt models"):  # also through preprocess_images
        preprocess_images(IMAGES[:2], NAMES[:2], _config(num_workers=2), None, models=PreprocessModels(None, None))

    # Four (pretended) GPUs: 0 means one worker per GPU; without a cache folder or with prebuilt
    # models it falls back to the in-process worker.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    gpu = _config(device=None)
    assert resolve_num_workers(0, torch.device("cuda")) == 4
    assert plan_workers(gpu, None, 10, has_cache=True, has_models=False) == 4
    assert plan_workers(gpu, "cuda:0", 10, has_cache=True, has_models=False) == 4  # as the datamanager asks
    assert plan_workers(gpu, None, 10, has_cache=True, has_models=True) == 1
    with pytest.warns(UserWarning, match="needs a cache folder"):
        assert plan_workers(gpu, None, 10, has_cache=False, has_models=False) == 1


def test_importing_is_cheap():
    code = (
        "import sys, oig_nerfstudio.preprocess.sharded;"
        "heavy = [m for m in ('open_clip', 'segment_anything', 'timm', 'cv2', 'rich') if m in sys.modules];"
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
