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
