"""ns-train's input checks and early stops (trainer.py): one message, no traceback, no run folder left.

Through the real command line where it matters: ``ns-train openinsgaussian`` on copies of the tiny
SYNTHETIC scene, broken in the ways a user breaks a scene.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from oig_nerfstudio.scripts.schedules import synthetic_args
from oig_nerfstudio.trainer import TrainingInputError, check_training_inputs, remove_untrained_run

SMALL_CLIP = "convnext_tiny"
FLAGS = ("--pipeline.datamanager.preprocess.random-weights", "--pipeline.datamanager.preprocess.sam-checkpoint")


def _no_weights_env(tmp_path):
    """No SAM checkpoint and no CLIP weights anywhere this process looks."""
    return {**os.environ, "OIG_WEIGHTS_DIR": str(tmp_path / "weights"), "HOME": str(tmp_path / "home"),
            "HF_HUB_CACHE": str(tmp_path / "hub"), "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


def _copy_scene(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("oig_cache"))
    return dst


def test_a_run_folder_is_removed_only_when_it_holds_nothing_but_its_config(tmp_path):
    out = tmp_path / "outputs"
    run = out / "scene" / "openinsgaussian" / "2024"
    (run / "nerfstudio_models").mkdir(parents=True)
    (run / "config.yml").write_text("x")
    assert remove_untrained_run(run, out)
    assert not (out / "scene").exists() and out.is_dir()  # the emptied parents go, the output folder stays
    (run / "nerfstudio_models").mkdir(parents=True)
    (run / "config.yml").write_text("x")
    (run / "nerfstudio_models" / "step-000000001.ckpt").write_text("a checkpoint")
    assert not remove_untrained_run(run, out)
    assert (run / "config.yml").exists() and (run / "nerfstudio_models" / "step-000000001.ckpt").exists()


def test_the_input_check_names_the_weights_flags(tiny_scene, tmp_path, monkeypatch):
    from oig_nerfstudio.configs import lerf_config

    for k, v in _no_weights_env(tmp_path).items():
        monkeypatch.setenv(k, v)
    config = lerf_config()
    config.data = tmp_path / "absent"
    with pytest.raises(TrainingInputError, match="does not exist"):
        check_training_inputs(config)
    config.data = tiny_scene
    check_training_inputs(config)  # language_features/: the langsplat source, no weights needed
    config.pipeline.datamanager.mask_source = "sam"
    with pytest.raises(TrainingInputError) as err:
        check_training_inputs(config)
    text = str(err.value)
    assert all(flag in text for flag in FLAGS), text
    assert "random_weights=" not in text and "sam_checkpoint" not in text


def _ns_train(args, env=None, timeout=600):
    exe = Path(sys.executable).parent / "ns-train"
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)


def _broken(kind, tiny_scene, tmp_path):
    """A scene folder broken in one way, and the words its message must contain."""
    if kind == "missing folder":
        return tmp_path / "no_such_scene", ["does not exist", "--data"]
    if kind == "empty folder":
        (tmp_path / "empty").mkdir()
        return tmp_path / "empty", ["neither a transforms.json", "oig-prepare"]
    scene = _copy_scene(tiny_scene, tmp_path / "scene")
    if kind == "missing image":
        (scene / "images" / "frame_00007.png").unlink()
        return scene, ["frame_00007.png", "do not exist"]
    if kind == "damaged image":
        image = scene / "images" / "frame_00005.png"
        image.write_bytes(image.read_bytes()[:200])
        return scene, ["frame_00005.png", "cannot be used for training", "intact copy"]
    return scene, list(FLAGS)  # missing weights


@pytest.mark.slow
@pytest.mark.parametrize("kind,extra", [
    ("missing folder", []), ("empty folder", []), ("missing image", []), ("damaged image", []),
    ("missing weights", ["--pipeline.datamanager.mask-source", "sam"]),
    # preprocessing in this process: the weights are found missing once the pipeline is built (the run folder exists)
    ("missing weights", ["--pipeline.datamanager.mask-source", "sam",
                         "--pipeline.datamanager.overlap-preprocessing", "False"]),
])
def test_ns_train_input_errors_end_with_one_message_and_no_run_folder(kind, extra, tiny_scene, tmp_path):
    data, words = _broken(kind, tiny_scene, tmp_path)
    out = tmp_path / "outputs"
    proc = _ns_train([*synthetic_args(data, out), *extra], env=_no_weights_env(tmp_path))
    said = proc.stdout + proc.stderr
    assert proc.returncode == 1, said[-3000:]
    assert "Traceback" not in said, said[-3000:]
    error = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(error) == 1, proc.stderr[-3000:]
    assert all(w in proc.stderr for w in words), proc.stderr[-3000:]
    assert not list(out.glob("**/config.yml")), sorted(out.rglob("*"))
    assert not list(out.glob("*")), sorted(out.rglob("*"))  # not even empty folders
    if not any("overlap-preprocessing" in a for a in extra):
        assert "Saving config" not in said  # stopped before nerfstudio printed or wrote anything


def _until(cmd, line_matches, sig, env):
    """Start ``cmd``; send ``sig`` at the first line ``line_matches`` accepts; returns (exit code, output, sent)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines, sent, deadline = [], False, time.time() + 600
    for line in proc.stdout:
        lines.append(line)
        if not sent and line_matches(line):
            proc.send_signal(sig)
            sent = True
        if time.time() > deadline:
            proc.kill()
            break
    return proc.wait(timeout=120), "".join(lines), sent


def _preprocessing_args(scene, out, cache, *extra, **schedule):
    return [*synthetic_args(scene, out, **schedule), "--pipeline.datamanager.mask-source", "gt",
            "--pipeline.datamanager.cache-dir", cache, "--pipeline.datamanager.preprocess.random-weights", "True",
            "--pipeline.datamanager.preprocess.clip-model", SMALL_CLIP, *extra]


@pytest.mark.slow
def test_sigterm_during_preprocessing_says_what_the_cache_kept_and_exits_143(tiny_scene, tmp_path):
    """Preprocessing before training (no overlap), stdout a pipe: plain progress lines; SIGTERM once some images
    are done ends with one line naming the cache and how to go on, status 143, no run folder."""
    out, cache = tmp_path / "outputs", tmp_path / "cache"
    cmd = [str(Path(sys.executable).parent / "ns-train"),
           *map(str, _preprocessing_args(tiny_scene, out, cache, "--pipeline.datamanager.overlap-preprocessing", "False"))]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    code, said, sent = _until(cmd, lambda line: "OpenInsGaussian preprocessing:" in line and "%" in line,
                              signal.SIGTERM, env)
    assert sent, said[-3000:]
    assert code == 143, said[-3000:]
    assert "Traceback" not in said, said[-3000:]
    line = next(line for line in said.splitlines() if line.startswith("SIGTERM during preprocessing"))
    done = len(list(cache.glob("*.npz")))
    assert done > 0 and f"{done} of " in line and str(cache) in line and "run the same command again" in line, line
    assert "images/s, about" in said  # the plain progress line with the rate and the time left
    assert not list(out.glob("**/config.yml"))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["process", "thread"])
def test_sigterm_while_waiting_for_the_background_saves_the_rgb_stage_and_prints_the_resume_command(tiny_scene,
                                                                                                  tmp_path, mode):
    """The interrupt ends the run with its checkpoint whether the background is a process or a thread (which the
    interpreter's exit ends mid-image)."""
    out, cache = tmp_path / "outputs", tmp_path / "cache"
    args = _preprocessing_args(tiny_scene, out, cache, "--pipeline.datamanager.background-mode", mode,
                               rgb=10)  # the RGB stage ends long before the preprocessing
    cmd = [str(Path(sys.executable).parent / "ns-train"), *map(str, args)]
    code, said, sent = _until(cmd, lambda line: "Waiting for the background preprocessing" in line, signal.SIGTERM,
                              {**os.environ, "PYTHONUNBUFFERED": "1"})
    assert sent and code == 143, said[-3000:]
    line = next(line for line in said.splitlines() if line.startswith("SIGTERM during preprocessing"))
    assert "checkpoint of step 9 saved" in line and "resume with: ns-train " in line and "--load-dir" in line, line
    assert list(out.glob("**/nerfstudio_models/step-000000009.ckpt")), sorted(out.rglob("*"))
