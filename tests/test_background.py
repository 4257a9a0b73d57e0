"""Tests of the preprocessing overlapped with the RGB stage (preprocess/background.py, and the
datamanager and pipeline that use it).

The images are small SYNTHETIC ones with given masks, so SAM is not needed; CLIP is a small ConvNeXt
with random weights: these tests check the plumbing, not the features.
"""

import json
import os

import numpy as np
import pytest

from oig_nerfstudio.preprocess.background import BackgroundPreprocess, BackgroundPreprocessError, gpu_has_room
from oig_nerfstudio.preprocess.per_image import PreprocessConfig
from oig_nerfstudio.preprocess.run import preprocess_images
from oig_nerfstudio.scripts.schedules import synthetic_args

from test_sam_masks import make_image  # noqa: E402 (pytest puts tests/ on sys.path)

SMALL_CLIP = "convnext_tiny"


def _inputs(n=2):
    images = [make_image(48, 64, seed=s) for s in range(n)]
    masks = []
    for s in range(n):
        m = np.full((48, 64), -1, dtype=np.int32)
        m[5:30, 4:30] = 0
        m[20:45, 35:60] = 1
        masks.append(m)
    return images, [f"frame_{s:05d}" for s in range(n)], masks


def _config(**kw):
    return PreprocessConfig(**{"clip_model": SMALL_CLIP, "random_weights": True, "device": "cpu", **kw})


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["process", "thread"])
def test_background_fills_the_cache_the_next_run_reads(tmp_path, mode):
    images, names, masks = _inputs()
    bg = BackgroundPreprocess.start(images, names, _config(), tmp_path / "cache", "cpu", masks, threads=1, mode=mode)
    waited = bg.wait(timeout=600)
    assert waited >= 0 and bg.done()
    again = preprocess_images(images, names, _config(), tmp_path / "cache", device="cpu", progress=False, masks=masks)
    assert [r.from_cache for r in again] == [True, True]  # nothing recomputed: the background did it all
    assert all(r.local.shape[0] == 2 for r in again)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["process", "thread"])
def test_a_failing_background_reports_why(tmp_path, mode):
    images, names, masks = _inputs(1)
    bg = BackgroundPreprocess.start(images, names, _config(clip_model="no_such_clip_model"), tmp_path / "c", "cpu",
                                    masks, mode=mode)
    with pytest.raises(BackgroundPreprocessError, match="no_such_clip_model"):
        bg.wait(timeout=600)


def test_a_thread_that_fails_before_preprocessing_still_reports(tmp_path, monkeypatch):
    """A failure in the thread before the preprocessing runs (here: the CUDA stream it makes) reaches the wait as
    the error, instead of leaving it waiting for a word that never comes."""
    import oig_nerfstudio.preprocess.background as background

    def no_stream(*args, **kwargs):
        raise RuntimeError("no stream today")

    import contextlib

    monkeypatch.setattr(background.torch.cuda, "device", lambda dev: contextlib.nullcontext())  # also without CUDA
    monkeypatch.setattr(background.torch.cuda, "Stream", no_stream)
    images, names, masks = _inputs(1)
    bg = BackgroundPreprocess.start(images, names, _config(), tmp_path / "c", "cuda", masks, mode="thread")
    with pytest.raises(BackgroundPreprocessError, match="no stream today"):
        bg.wait(timeout=60)


def test_an_unknown_background_mode_is_refused(tmp_path):
    images, names, masks = _inputs(1)
    with pytest.raises(ValueError, match="'process' or 'thread'"):
        BackgroundPreprocess.start(images, names, _config(), tmp_path / "c", "cpu", masks, mode="fork")


def test_the_images_travel_to_the_process_by_their_own_pipe_not_as_its_arguments(tmp_path, monkeypatch):
    """A spawned child reads its pickled arguments only after importing the parent's main module, and the parent's
    Process.start blocks until it has: so start() must not put the images in the arguments (it would wait for the
    child's imports). Here a stand-in Process records its arguments and starts nothing; the images and masks then
    come, unchanged, out of the payload pipe the sender thread fills."""
    import oig_nerfstudio.preprocess.background as background

    real = background.mp.get_context("spawn")
    started = {}

    class RecordingProcess:
        def __init__(self, target, args, name, daemon):  # keeps its own end of the payload pipe, as a child would
            from multiprocessing.connection import Connection

            own = Connection(os.dup(args[1].fileno()), writable=False)
            started.update(target=target, args=(args[0], own, *args[2:]))

        def start(self):
            started["started"] = True

        def is_alive(self):
            return False

    class Context:
        def Pipe(self, duplex=True):
            return real.Pipe(duplex=duplex)

        Process = RecordingProcess

    monkeypatch.setattr(background.mp, "get_context", lambda method: Context())
    images, names, masks = _inputs(2)
    images[0] = np.zeros((512, 512, 3), dtype=np.uint8) + 7  # larger than a pipe's buffer
    BackgroundPreprocess.start(images, names, _config(), tmp_path / "c", "cpu", masks, threads=1)
    assert started["started"] and started["target"] is background._process_child

    def arrays(x):
        if isinstance(x, np.ndarray):
            yield x
        elif isinstance(x, (list, tuple)):
            for y in x:
                yield from arrays(y)

    assert not list(arrays(started["args"]))  # no image, no mask among the arguments
    payload = started["args"][1]
    assert payload.poll(30)
    got_images, got_masks = payload.recv()
    assert all(np.array_equal(a, b) for a, b in zip(got_images, images)) and len(got_images) == 2
    assert all(np.array_equal(a, b) for a, b in zip(got_masks, masks)) and len(got_masks) == 2


def test_a_process_whose_images_never_arrive_reports_why():
    """The parent gone before sending (its end of the payload pipe closed): the child reports that, not a hang."""
    import multiprocessing as mp

    import oig_nerfstudio.preprocess.background as background

    status_in, status_out = mp.Pipe(duplex=False)
    payload_in, payload_out = mp.Pipe(duplex=False)
    payload_out.close()
    background._process_child(status_out, payload_in, ["frame_00000"], _config(), "unused", "cpu", 0)
    status, message = status_in.recv()
    assert status == "error" and "never arrived" in message


def test_the_watcher_sets_stop_once_the_parent_is_gone_and_not_before():
    import threading

    import oig_nerfstudio.preprocess.background as background

    here = threading.Event()
    watcher = threading.Thread(target=background._watch_parent, args=(os.getppid(), here, 0.01), daemon=True)
    watcher.start()
    assert not here.wait(0.3)  # the parent is still there
    here.set()
    watcher.join(5)
    assert not watcher.is_alive()  # a set stop ends the watcher
    gone = threading.Event()  # a pid that is not our parent: as if we had been reparented
    threading.Thread(target=background._watch_parent, args=(os.getppid() + 1_000_000, gone, 0.01), daemon=True).start()
    assert gone.wait(5)


_ORPHAN_PARENT = """
import sys, time
import numpy as np
from oig_nerfstudio.preprocess.background import BackgroundPreprocess
from oig_nerfstudio.preprocess.per_image import PreprocessConfig
if __name__ == "__main__":
    n = int(sys.argv[2])
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(n)]
    masks = [np.zeros((48, 64), dtype=np.int32) for _ in range(n)]
    config = PreprocessConfig(clip_model="convnext_tiny", random_weights=True, device="cpu")
    bg = BackgroundPreprocess.start(images, [f"frame_{i:05d}" for i in range(n)], config, sys.argv[1], "cpu",
                                    masks, threads=1)
    print(bg.process.pid, flush=True)
    time.sleep(3600)
"""


def _ended(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")  # a zombie nobody reaps has ended too
    except FileNotFoundError:
        return True


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")
def test_a_process_whose_training_process_is_killed_stops_and_keeps_what_it_cached(tmp_path):
    """SIGKILL runs no exit handler in the training process, so nothing there ends its background child: the child
    must notice on its own, end after its image in progress, and leave its finished images in the cache."""
    import signal
    import subprocess
    import sys
    import time

    from oig_nerfstudio.preprocess.feature_cache import FeatureCache

    n, cache_dir = 3000, tmp_path / "cache"  # far more images than the child gets through before the deadline
    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(cache_dir), str(n)], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 300
        while not (cache_dir.is_dir() and any(cache_dir.rglob("*.npz"))):  # the child is through its imports
            assert time.monotonic() < deadline and parent.poll() is None, "the child cached nothing"
            time.sleep(0.2)
        parent.send_signal(signal.SIGKILL)
        parent.wait(30)
        deadline = time.monotonic() + 60
        while not _ended(child):
            assert time.monotonic() < deadline, "the orphaned child is still running"
            time.sleep(0.2)
    finally:
        if parent.poll() is None:
            parent.kill()
        if child is not None and not _ended(child):
            os.kill(child, signal.SIGKILL)
    cache = FeatureCache(cache_dir)
    done = [i for i in range(n) if cache.path_for(f"frame_{i:05d}").exists()]
    assert 0 < len(done) < n  # stopped early, with what it had finished kept


def test_the_cpu_always_has_room():
    assert gpu_has_room("cpu", needed_gb=1e9)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["process"])  # the thread through ns-train: tests/test_trainer.py's SIGTERM case
def test_training_overlaps_preprocessing_and_waits_at_the_instance_stage(tiny_scene, tmp_path, cli, mode):
    """ns-train with SAM-style preprocessing (here CLIP on the ground-truth masks): it starts in the
    background, the instance stage waits for it, the wait is recorded, and the binding runs on its masks."""
    out = tmp_path / "run"
    args = [*synthetic_args(tiny_scene, out, rgb=40, instance=20, coarse=10, fine=10, every=5),
            "--pipeline.datamanager.mask-source", "gt", "--pipeline.datamanager.cache-dir", tmp_path / "cache",
            "--pipeline.datamanager.preprocess.random-weights", "True",
            "--pipeline.datamanager.preprocess.clip-model", SMALL_CLIP,
            "--pipeline.datamanager.background-mode", mode]
    proc = cli(["ns-train", *args])
    log = proc.stdout
    assert f"in the background ({mode}) while the RGB stage trains" in log
    assert "Background preprocessing done" in log
    stats = json.loads(next(out.glob("**/stage_stats.json")).read_text())
    assert stats["notes"]["preprocess_wait_seconds"] >= 0
    assert list(stats["stages"]) == ["rgb", "instance", "coarse", "fine"]
    assert stats["language"]["num_leaves"] > 0  # the binding ran on the masks the background made


@pytest.mark.slow
def test_a_stopped_thread_starts_no_further_image_and_ends(tmp_path):
    """stop() (what the interpreter's exit calls for a thread still running) ends the thread after its image in
    progress; what it finished stays cached, and the wait then says it was stopped."""
    images, names, masks = _inputs(6)
    bg = BackgroundPreprocess.start(images, names, _config(), tmp_path / "cache", "cpu", masks, mode="thread")
    bg.stop(timeout=600)
    assert bg.done()
    assert len(list((tmp_path / "cache").glob("*.npz"))) < 6
    with pytest.raises(BackgroundPreprocessError, match="stopped"):
        bg.wait(timeout=60)


def test_preprocessing_with_its_stop_set_computes_nothing(tmp_path):
    import threading

    from oig_nerfstudio.preprocess.run import PreprocessingStopped

    images, names, masks = _inputs(2)
    stop = threading.Event()
    stop.set()
    with pytest.raises(PreprocessingStopped, match="frame_00000"):
        preprocess_images(images, names, _config(), tmp_path / "cache", device="cpu", progress=False, masks=masks,
                          stop=stop)
    assert not list((tmp_path / "cache").glob("*.npz"))
