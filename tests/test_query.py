"""oig-query (scripts/query.py) on runs that cannot answer: it says what the run lacks before any weights.

Through the real command line: short ``ns-train`` runs on a copy of the tiny SYNTHETIC scene without its
text-embedding table, so that a query would otherwise go looking for the CLIP weights.
"""

import os
import shutil

import pytest

from oig_nerfstudio.scripts.schedules import synthetic_args


def _no_weights_env(tmp_path):
    return {**os.environ, "OIG_WEIGHTS_DIR": str(tmp_path / "weights"), "HOME": str(tmp_path / "home"),
            "HF_HUB_CACHE": str(tmp_path / "hub"), "HF_HUB_OFFLINE": "1"}


def _run_cli(args, env, check=True):
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / args[0]
    proc = subprocess.run([str(exe), *map(str, args[1:])], capture_output=True, text=True, env=env, timeout=900)
    if check:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("how,extra,words", [
    ("rgb only", ["--pipeline.datamanager.mask-source", "none"], ["trained RGB only", "mask-source none"]),
    ("stopped early", [], ["no instances yet", "its checkpoint is at step 9", "--load-dir",
                           "--max-num-iterations"]),
])
def test_a_run_without_instances_or_language_says_so_before_any_weights(how, extra, words, tiny_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("oig_cache", "text_embeddings.json"))
    out = tmp_path / "run"
    env = _no_weights_env(tmp_path)
    _run_cli(["ns-train", *synthetic_args(scene, out), *extra, "--max-num-iterations", "10"], env)
    config = next(out.glob("**/config.yml"))
    proc = _run_cli(["oig-query", "--load-config", config, "--text", "red ball"], env, check=False)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    said = proc.stderr.strip().splitlines()[-1]
    assert said.startswith("cannot answer: this run has no instances"), said
    assert all(w in said for w in words), said
    assert "CLIP weights" not in proc.stdout + proc.stderr and "hub repo" not in proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    proc = _run_cli(["oig-export", "--load-config", config, "--output", tmp_path / "x.ply", "--label-text", "ball"],
                    env, check=False)
    assert proc.returncode == 1 and "cannot export by text: this run has no instances" in proc.stderr
    _run_cli(["oig-export", "--load-config", config, "--output", tmp_path / "x.ply"], env)  # no text: exports
