"""benchmarks/fast_preset.py's rows from earlier calls (``--rows``): kept as they are, their runs not trained
again, refused where they were measured on other scenes. No training runs here: every run of the call is
covered by the given rows, or the call is refused before any scene is made."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "fast_preset.py"
SCENE = {"corrupt": "0.25", "width": "320", "height": "240", "views": "100", "points": "3000", "min_views": "3",
         "min_gaussians": "10"}


def row(layout: str, seed: int, run: str, miou: float) -> dict:
    return {"layout": layout, "seed": seed, "corrupt": 0.25, "run": run, "method": "m", "extra": [],
            "miou": miou, "macc@0.25": 1.0, "miou_whole": miou, "macc@0.25_whole": 1.0, "miou_of_ceiling": 1.0,
            "train_seconds": 1.0, "commit": "abc1234", "card": "some card"}


def write_rows(path: Path, rows: list, **args) -> Path:
    path.write_text(json.dumps({"results": rows, "args": {**SCENE, **args}}))
    return path


def call(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), "--out", str(tmp_path / "out"), "--device", "cpu", "--layouts", "small",
           "--seeds", "0", "1", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_rows_of_an_earlier_call_are_kept_with_their_commit_and_no_run_is_trained(tmp_path):
    earlier = write_rows(tmp_path / "a.json", [row("small", 0, "default", 0.7), row("small", 1, "default", 0.8),
                                               row("ring", 0, "default", 0.9)])
    later = write_rows(tmp_path / "b.json", [row("small", 0, "fast", 0.71), row("small", 1, "fast", 0.79)])
    done = call(tmp_path, "--rows", str(earlier), str(later))
    assert done.returncode == 0, done.stderr
    kept = json.loads((tmp_path / "out" / "fast_preset.json").read_text())["results"]
    # the ring layout is not this call's, so its row stays out; nothing was trained (no scene folder)
    assert sorted((r["seed"], r["run"], r["miou"]) for r in kept) == [(0, "default", 0.7), (0, "fast", 0.71),
                                                                      (1, "default", 0.8), (1, "fast", 0.79)]
    assert {r["commit"] for r in kept} == {"abc1234"} and {r["card"] for r in kept} == {"some card"}
    assert not (tmp_path / "out" / "small_s0").exists()
    # a second call with the same rows keeps each once
    again = call(tmp_path, "--rows", str(earlier), str(later))
    assert again.returncode == 0, again.stderr
    assert len(json.loads((tmp_path / "out" / "fast_preset.json").read_text())["results"]) == 4


@pytest.mark.parametrize("content, message", [
    (None, "not a fast_preset.json"),
    ("{not json", "not a fast_preset.json"),
    (json.dumps({"results": [], "args": {**SCENE, "width": "160"}}), "width 160 here 320"),
])
def test_rows_from_other_scenes_or_a_broken_file_are_refused_before_any_training(tmp_path, content, message):
    path = tmp_path / "rows.json"
    if content is not None:
        path.write_text(content)
    done = call(tmp_path, "--rows", str(path))
    assert done.returncode != 0 and message in done.stderr, done.stderr
    assert not (tmp_path / "out" / "small_s0").exists()
