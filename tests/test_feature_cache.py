"""Tests of oig_nerfstudio.preprocess.feature_cache (and of the preprocessing's cache key)."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest

from oig_nerfstudio.preprocess import per_image
from oig_nerfstudio.preprocess.feature_cache import (
    CacheEntry,
    CacheWarning,
    FeatureCache,
    image_digest,
    make_key,
)
from oig_nerfstudio.preprocess.per_image import NOT_KEYED, NOT_KEYED_SAM, PreprocessConfig, cache_settings
from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig


def _entry(n: int = 3, d: int = 8, seed: int = 0, local: bool = True) -> CacheEntry:
    rng = np.random.default_rng(seed)
    mask_map = rng.integers(-1, max(n, 1), (12, 16)).astype(np.int32) if n else -np.ones((12, 16), np.int32)
    feats = rng.normal(size=(n, d)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True) + 1e-12
    return CacheEntry(
        mask_map=mask_map,
        local=feats.copy() if local else None,
        context=feats[::-1].copy(),
        scores=rng.random(n).astype(np.float32),
        meta={"note": "test"},
    )


IMAGE = np.arange(12 * 16 * 3, dtype=np.uint8).reshape(12, 16, 3)
BASE = PreprocessConfig(random_weights=False)


def test_hit_and_miss(tmp_path):
    cache = FeatureCache(tmp_path / "oig_cache")
    key = make_key(image_digest(IMAGE), cache_settings(BASE))
    assert cache.lookup("frame_0001.png", key).status == "miss"
    entry = _entry()
    path = cache.save("frame_0001.png", key, entry)
    assert path.parent == tmp_path / "oig_cache" and path.suffix == ".npz"
    found = cache.lookup("frame_0001.png", key)
    assert found.status == "hit"
    np.testing.assert_array_equal(found.entry.mask_map, entry.mask_map)
    np.testing.assert_allclose(found.entry.local, entry.local, atol=1e-3)  # stored as float16
    np.testing.assert_allclose(found.entry.context, entry.context, atol=1e-3)
    np.testing.assert_array_equal(found.entry.scores, entry.scores)
    assert found.entry.meta["note"] == "test" and found.entry.meta["num_masks"] == 3
    assert cache.lookup("frame_0002.png", key).status == "miss"
    # Names never collide, even when their readable parts are the same.
    assert cache.path_for("a/b.png") != cache.path_for("a_b.png")


def test_zero_masks_and_missing_local(tmp_path):
    cache = FeatureCache(tmp_path)
    key = make_key(image_digest(IMAGE), cache_settings(BASE))
    cache.save("empty", key, _entry(n=0))
    found = cache.lookup("empty", key)
    assert found.status == "hit" and found.entry.num_masks == 0 and found.entry.local.shape == (0, 8)
    assert (found.entry.mask_map == -1).all()
    cache.save("nolocal", key, _entry(local=False))
    assert cache.lookup("nolocal", key).status == "hit"
    assert cache.lookup("nolocal", key, need_local=True).status == "stale"


def _variants():
    """(label, config) pairs, each changing exactly one keyed setting of BASE."""
    out = [
        ("level", dataclasses.replace(BASE, level="part")),
        ("sam_model_type", dataclasses.replace(BASE, sam_model_type="vit_b")),
        ("sam_checkpoint", "FILE:sam"),
        ("paint_order", dataclasses.replace(BASE, paint_order="given")),
        ("max_height", dataclasses.replace(BASE, max_height=720)),
        ("clip_model", dataclasses.replace(BASE, clip_model="convnext_base")),
        ("clip_pretrained", dataclasses.replace(BASE, clip_pretrained="laion2b_s13b_b82k")),
        ("clip_checkpoint", "FILE:clip"),
        ("random_weights", dataclasses.replace(BASE, random_weights=True)),
        ("clip_precision", dataclasses.replace(BASE, clip_precision="bfloat16")),  # auto is float32 on the CPU
    ]
    for f in dataclasses.fields(SamMaskConfig):
        if f.name in NOT_KEYED_SAM:
            continue
        value = getattr(BASE.sam, f.name)
        if isinstance(value, str):  # encoder/decoder precision: auto and float32 are float32 on the CPU
            new = "bfloat16"
        else:
            new = value + 1 if isinstance(value, int) else value * 0.9
        out.append((f"sam.{f.name}", dataclasses.replace(BASE, sam=dataclasses.replace(BASE.sam, **{f.name: new}))))
    return out


VARIANTS = _variants()


def test_every_setting_is_keyed_or_declared_unkeyed():
    labels = {label.split(".")[0] for label, _ in VARIANTS} | {label for label, _ in VARIANTS}
    for f in dataclasses.fields(PreprocessConfig):
        assert f.name in labels or f.name in NOT_KEYED, f"PreprocessConfig.{f.name} is neither keyed nor in NOT_KEYED"
    for f in dataclasses.fields(SamMaskConfig):
        assert f"sam.{f.name}" in labels or f.name in NOT_KEYED_SAM


@pytest.mark.parametrize("label,variant", VARIANTS, ids=[label for label, _ in VARIANTS])
def test_invalidation_on_every_keyed_setting(tmp_path, label, variant):
    if isinstance(variant, str):  # an explicit checkpoint file
        weights = tmp_path / "weights.pth"
        weights.write_bytes(b"0" * 10)
        field = "sam_checkpoint" if variant.endswith("sam") else "clip_checkpoint"
        variant = dataclasses.replace(BASE, **{field: weights})
    cache = FeatureCache(tmp_path / "cache")
    digest = image_digest(IMAGE)
    cache.save("img", make_key(digest, cache_settings(BASE)), _entry())
    new_key = make_key(digest, cache_settings(variant))
    found = cache.lookup("img", new_key)
    assert found.status == "stale" and "other settings" in found.reason
    with pytest.warns(CacheWarning, match="recomputing"):
        assert cache.load("img", new_key) is None


def test_invalidation_on_image_content_and_code_version(tmp_path, monkeypatch):
    cache = FeatureCache(tmp_path)
    settings = cache_settings(BASE)
    cache.save("img", make_key(image_digest(IMAGE), settings), _entry())
    changed = IMAGE.copy()
    changed[0, 0, 0] += 1
    assert cache.lookup("img", make_key(image_digest(changed), settings)).status == "stale"
    monkeypatch.setattr(per_image, "CODE_VERSION", "another-version")
    assert cache.lookup("img", make_key(image_digest(IMAGE), cache_settings(BASE))).status == "stale"


def test_unkeyed_settings_keep_the_key():
    key = make_key("x", cache_settings(BASE))
    for cfg in (
        dataclasses.replace(BASE, clip_batch_size=3, compute_local=False, compute_context=False, device="cpu"),
        dataclasses.replace(BASE, sam=dataclasses.replace(BASE.sam, points_per_batch=7)),
    ):
        assert make_key("x", cache_settings(cfg)) == key
    # Torch and numpy images of the same pixels hash alike.
    import torch

    assert image_digest(torch.from_numpy(IMAGE)) == image_digest(IMAGE)


def test_the_digest_is_the_sha256_of_shape_dtype_and_bytes_so_existing_caches_keep_their_keys():
    """The digest reads the pixels without copying them; it must stay the hash of ``arr.tobytes()`` (every cache
    written before keys its entries by it), for any shape, dtype, byte order and memory layout."""
    import hashlib

    rng = np.random.default_rng(3)
    cases = [
        IMAGE,
        rng.integers(-1, 40, (37, 53), dtype=np.int32),  # a mask map
        rng.random((5, 7, 3)).astype(np.float16),
        rng.integers(0, 9, (4, 6)).astype(">i4"),  # big-endian
        np.zeros((0, 4, 3), dtype=np.uint8),  # empty
        np.asarray(7, dtype=np.int64),  # 0-d
        rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)[::2, 1::3],  # not contiguous
    ]
    for arr in cases:
        c = np.ascontiguousarray(arr)
        want = hashlib.sha256(f"{c.shape}|{c.dtype.str}|".encode() + c.tobytes()).hexdigest()
        assert image_digest(arr) == want, (arr.shape, arr.dtype)


@pytest.mark.parametrize("which", ["sam.encoder_precision", "sam.decoder_precision", "clip_precision"])
def test_precisions_are_keyed_as_resolved_on_the_device(which):
    # The other two precisions pinned to float32, so only the one under test resolves per device.
    pinned = dataclasses.replace(BASE.sam, encoder_precision="float32", decoder_precision="float32")
    base = dataclasses.replace(BASE, sam=pinned, clip_precision="float32")

    def key(precision, device):
        if which.startswith("sam."):
            cfg = dataclasses.replace(base, sam=dataclasses.replace(pinned, **{which[4:]: precision}))
        else:
            cfg = dataclasses.replace(base, clip_precision=precision)
        return make_key("x", cache_settings(cfg, device))

    assert key("auto", "cpu") == key("float32", "cpu") == key("float32", "cuda") == key("auto", None)
    assert key("auto", "cuda") == key("bfloat16", "cuda") == key("bfloat16", "cpu")
    assert key("auto", "cuda") != key("auto", "cpu")
    what = {"sam.encoder_precision": "SAM encoder", "sam.decoder_precision": "SAM decoder", "clip_precision": "CLIP"}[which]
    with pytest.raises(ValueError, match=f"unknown {what} precision"):
        key("half", "cpu")


def test_recovery_from_truncated_and_garbage_entries(tmp_path):
    cache = FeatureCache(tmp_path)
    key = make_key(image_digest(IMAGE), cache_settings(BASE))
    path = cache.save("img", key, _entry())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk or a copy cut short
    found = cache.lookup("img", key)
    assert found.status == "corrupt" and "unreadable" in found.reason
    with pytest.warns(CacheWarning, match="corrupt"):
        assert cache.load("img", key) is None
    path.write_bytes(b"not an npz at all")
    assert cache.lookup("img", key).status == "corrupt"
    with open(path, "wb") as f:
        np.savez(f, mask_map=np.zeros((2, 2)))  # readable, but no scores / meta
    assert cache.lookup("img", key).status == "corrupt"
    cache.save("img", key, _entry())  # recomputed: readable again
    assert cache.lookup("img", key).status == "hit"


def test_inconsistent_entry_is_refused(tmp_path):
    cache = FeatureCache(tmp_path)
    bad = _entry()
    bad.mask_map[0, 0] = 7  # an id without a feature row
    with pytest.raises(ValueError, match="do not fit"):
        cache.save("img", "k", bad)


def test_crash_mid_write_leaves_no_valid_entry(tmp_path, monkeypatch):
    cache = FeatureCache(tmp_path)
    key = make_key(image_digest(IMAGE), cache_settings(BASE))

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("killed between write and rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        cache.save("img", key, _entry())
    monkeypatch.undo()
    assert cache.lookup("img", key).status == "miss"
    assert list(tmp_path.iterdir()) == []  # the temporary file was removed too

    # An older entry survives a crashed rewrite untouched.
    cache.save("img", key, _entry(seed=1))
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        cache.save("img", key, _entry(seed=2))
    monkeypatch.undo()
    found = cache.lookup("img", key)
    assert found.status == "hit"
    np.testing.assert_array_equal(found.entry.scores, _entry(seed=1).scores)


def test_leftover_temporaries_are_ignored_and_cleaned(tmp_path):
    cache = FeatureCache(tmp_path)
    key = make_key(image_digest(IMAGE), cache_settings(BASE))
    stem = cache.path_for("img").stem
    partial = tmp_path / f".{stem}.abc{FeatureCache.TEMP_SUFFIX}"  # what a killed process leaves
    partial.write_bytes(b"PK\x03\x04 half an archive")
    assert cache.lookup("img", key).status == "miss"
    old = time.time() - 2 * FeatureCache.STALE_TEMP_SECONDS
    os.utime(partial, (old, old))
    FeatureCache(tmp_path)
    assert not partial.exists()


@pytest.mark.parametrize("umask,mode", [(0o002, 0o664), (0o022, 0o644), (0o077, 0o600)])
def test_entry_files_follow_the_umask(tmp_path, umask, mode):
    from oig_nerfstudio.preprocess.feature_cache import current_umask

    cache = FeatureCache(tmp_path)
    before = os.umask(umask)
    try:
        assert current_umask() == umask
        path = cache.save("img", "k", _entry())
        lock = cache.try_lock("other")
        lock_mode = cache.lock_path("other").stat().st_mode & 0o777
        cache.release(lock)
    finally:
        os.umask(before)
    assert path.stat().st_mode & 0o777 == mode
    assert lock_mode == mode


@pytest.mark.parametrize("field", ["local", "context", "scores"])
def test_non_finite_entry_is_corrupt_and_named(tmp_path, field):
    cache = FeatureCache(tmp_path)
    path = cache.save("img", "k", _entry())
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays[field] = arrays[field].copy()
    arrays[field].reshape(arrays[field].shape[0], -1)[1, 0] = np.nan
    np.savez(path, **arrays)
    found = cache.lookup("img", "k")
    assert found.status == "corrupt"
    assert str(path) in found.reason and f"{field} holds NaN or infinite values (row 1" in found.reason
    with pytest.warns(CacheWarning, match="recomputing"):
        assert cache.load("img", "k") is None


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    return int(proc.stdout)


def _write_lock(cache: FeatureCache, name: str, **info) -> None:
    import json
    import socket

    info = {"pid": os.getpid(), "host": socket.gethostname(), "process_start": None, "created": time.time(),
            "token": "theirs", **info}
    cache.lock_path(name).write_text(json.dumps(info))


def test_lock_is_exclusive_until_released(tmp_path):
    cache, other = FeatureCache(tmp_path), FeatureCache(tmp_path)  # two users of one folder
    lock = cache.try_lock("img")
    assert lock is not None and cache.lock_path("img").exists()
    assert other.try_lock("img") is None  # held by a live process (this one)
    assert other.holder("img")["pid"] == os.getpid()
    assert other.try_lock("img2") is not None  # locks are per entry
    cache.release(lock)
    assert not cache.lock_path("img").exists() and other.holder("img") is None
    again = other.try_lock("img")
    assert again is not None
    cache.release(lock)  # releasing a lock that is no longer ours leaves the new holder's file alone
    assert cache.lock_path("img").exists()
    other.release(again)


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
    cache = FeatureCache(tmp_path)
    _write_lock(cache, "img", pid=_dead_pid())
    assert cache.holder("img") is None
    lock = cache.try_lock("img")
    assert lock is not None and "theirs" not in cache.lock_path("img").read_text()
    cache.release(lock)


def test_lock_of_a_reused_pid_is_taken_over(tmp_path):
    from oig_nerfstudio.preprocess.feature_cache import _process_start

    start = _process_start(os.getpid())
    if start is None:
        pytest.skip("no /proc: process start times are unknown here")
    cache = FeatureCache(tmp_path)
    _write_lock(cache, "img", process_start=start + 1)  # this pid, but another process's start time
    assert cache.try_lock("img") is not None


def test_lock_not_refreshed_is_stale_and_other_hosts_count_by_refresh(tmp_path):
    cache = FeatureCache(tmp_path)
    _write_lock(cache, "img", host="another-machine", pid=1)
    assert cache.try_lock("img") is None  # fresh: its holder may be working on the other machine
    old = time.time() - 2 * FeatureCache.LOCK_STALE_SECONDS
    os.utime(cache.lock_path("img"), (old, old))
    assert cache.try_lock("img") is not None
    _write_lock(cache, "img2")  # alive (this process) but not refreshed: hung
    os.utime(cache.lock_path("img2"), (old, old))
    assert cache.try_lock("img2") is not None
    _write_lock(cache, "img3")
    assert cache.try_lock("img3") is None and cache.try_lock("img3", take_over=True) is not None


def test_held_locks_are_refreshed(tmp_path, monkeypatch):
    monkeypatch.setattr(FeatureCache, "LOCK_HEARTBEAT_SECONDS", 0.05)
    cache = FeatureCache(tmp_path)
    lock = cache.try_lock("img")
    old = time.time() - 1000
    os.utime(lock.path, (old, old))
    deadline = time.time() + 30
    while lock.path.stat().st_mtime < old + 500 and time.time() < deadline:
        time.sleep(0.05)
    assert lock.path.stat().st_mtime > old + 500
    cache.release(lock)
