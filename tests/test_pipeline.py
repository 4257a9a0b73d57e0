"""Tests of the pipeline's training steps (pipeline.py): interrupts, resume, the schedule's end.

Through the real command line: ``ns-train`` is started on the tiny SYNTHETIC scene, signalled, and
resumed with ``--load-dir``; the resumed run must end where the uninterrupted one ends, with the same
Gaussians, codebook and bound leaves (bit for bit on the CPU: training there is deterministic).
"""

import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from oig_nerfstudio.scripts.schedules import synthetic_args

SCHEDULE = dict(rgb=40, instance=40, coarse=20, fine=20, every=10)
TOTAL = sum(SCHEDULE[k] for k in ("rgb", "instance", "coarse", "fine"))


def _ns_train(args):
    return [str(Path(sys.executable).parent / "ns-train"), *map(str, args)]


def _args(scene, out, *extra):
    return [*synthetic_args(scene, out, **SCHEDULE), "--timestamp", "run", *extra]


def _run(cmd, timeout=900):
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _checkpoint(out):
    ckpts = sorted(Path(out).glob("**/nerfstudio_models/*.ckpt"))
    assert ckpts, f"no checkpoint under {out}"
    return ckpts[-1], torch.load(ckpts[-1], map_location="cpu", weights_only=False)


def _interrupt(cmd, sig, after_line):
    """Start ``cmd``, send ``sig`` once a line containing ``after_line`` is printed; returns (code, output)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = []
    deadline = time.time() + 900
    sent = False
    for line in proc.stdout:
        lines.append(line)
        if not sent and after_line in line:
            proc.send_signal(sig)
            sent = True
        if time.time() > deadline:
            proc.kill()
            break
    code = proc.wait(timeout=120)
    return code, "".join(lines), sent


@pytest.mark.slow
def test_sigterm_saves_and_resume_equals_the_uninterrupted_run(tiny_scene, tmp_path):
    full = tmp_path / "full"
    _run(_ns_train(_args(tiny_scene, full)))
    ref_path, ref = _checkpoint(full)
    assert ref_path.name == f"step-{TOTAL - 1:09d}.ckpt"

    part = tmp_path / "part"
    code, out, sent = _interrupt(_ns_train(_args(tiny_scene, part)), signal.SIGTERM, "instance-feature stage")
    assert sent, out[-3000:]
    assert code == 143, out[-3000:]
    assert "Interrupted at step" in out and "resume with:" in out, out[-2000:]
    cut_path, cut = _checkpoint(part)
    assert SCHEDULE["rgb"] <= cut["step"] < TOTAL - 1

    # the hint is the whole command: the original command line with --load-dir; it is what resumes here
    hint = out.split("resume with:", 1)[1].strip().splitlines()[0]
    printed = shlex.split(hint)
    assert printed == ["ns-train", *map(str, _args(tiny_scene, part, "--load-dir", cut_path.parent))], hint
    resumed = _run(_ns_train(printed[1:]))
    assert f"Resuming at step {cut['step'] + 1}" in resumed.stdout
    end_path, end = _checkpoint(part)
    assert end_path.name == ref_path.name  # the configured end, not max-num-iterations more steps
    assert end["step"] == ref["step"] == TOTAL - 1
    a, b = ref["pipeline"], end["pipeline"]
    keys = [k for k in a if isinstance(a[k], torch.Tensor)]
    assert keys == [k for k in b if isinstance(b[k], torch.Tensor)]
    for k in keys:
        assert torch.equal(a[k], b[k]), k
    ea, eb = a["_model._extra_state"], b["_model._extra_state"]
    for name in ("leaf_embeddings", "leaf_valid", "leaf_num_views", "gaussian_mask_votes"):
        assert torch.equal(ea[name], eb[name]), name
    for k, v in ea["codebook"].items():
        assert torch.equal(v, eb["codebook"][k]), k
    assert list(ea["stage_stats"]) == list(eb["stage_stats"]) == ["rgb", "instance", "coarse", "fine"]
    # each process notes its start-up: one for the uninterrupted run, the cut one's and the resumed one's here
    startups = ea["stage_notes"]["startup_seconds"], eb["stage_notes"]["startup_seconds"]
    assert len(startups[0]) == 1 and len(startups[1]) == 2 and all(0 < s < 600 for s in startups[0] + startups[1])
    assert ea["language_info"]["num_bound_leaves"] == eb["language_info"]["num_bound_leaves"] > 0


@pytest.mark.slow
def test_resume_past_the_end_trains_nothing_and_says_so(tiny_scene, tmp_path):
    """A checkpoint already at the configured end: the resumed run warns and adds no step."""
    out = tmp_path / "short"
    short = dict(SCHEDULE, coarse=0, fine=0)
    args = [*synthetic_args(tiny_scene, out, **dict(short, rgb=10, instance=10)), "--timestamp", "run"]
    _run(_ns_train(args))
    ckpt_path, ckpt = _checkpoint(out)
    again = _run(_ns_train([*args, "--load-dir", ckpt_path.parent]))
    assert "nothing left to train" in again.stdout
    assert _checkpoint(out)[1]["step"] == ckpt["step"]


def test_the_resume_command_replaces_the_original_load_dir():
    from oig_nerfstudio.pipeline import resume_command

    argv = ["/env/bin/ns-train", "openinsgaussian", "--data", "my scene", "--load-dir", "old/models",
            "--load-step=5", "--max-num-iterations", "70000"]
    assert resume_command(Path("outputs/x/nerfstudio_models"), argv) == (
        "ns-train openinsgaussian --data 'my scene' --max-num-iterations 70000 --load-dir outputs/x/nerfstudio_models")
    assert resume_command(Path("m"), ["/usr/lib/nerfstudio/scripts/train.py", "openinsgaussian"]) == (
        "ns-train openinsgaussian --load-dir m")
