"""Tests of the per-stage timings (model/stage_stats.py)."""

import json

import pytest
import torch

from oig_nerfstudio.model.stage_stats import STATS_WINDOW, StageStats

CPU = torch.device("cpu")


class CountingClock:
    """A clock that counts how often the timer synchronises (each call would wait for the GPU)."""

    def __init__(self):
        self.calls = 0

    def __call__(self) -> float:
        self.calls += 1
        return float(self.calls)  # one "second" per call: the figures are then exact


def _run(stats: StageStats, stage_at, steps: int) -> None:
    for step in range(steps):
        stats.begin_step(stage_at(step), CPU, {})
        stats.end_step(CPU, num_gaussians=7)


def test_stage_written_when_the_next_stage_starts(tmp_path):
    """Each completed stage's figures reach stage_stats.json at the next stage's first step, so a run cut
    short (a time limit, an interrupt) keeps them."""
    stats = StageStats(True, CountingClock())
    stats.run_dir = tmp_path / "run"
    path = stats.run_dir / "stage_stats.json"
    _run(stats, lambda step: "rgb" if step < 3 else "instance", 3)
    assert not path.exists()  # the RGB stage is still running
    stats.begin_step("instance", CPU, {})
    written = json.loads(path.read_text())["stages"]
    assert list(written) == ["rgb"] and written["rgb"]["steps"] == 3 and written["rgb"]["num_gaussians"] == 7


def test_synchronises_per_window_not_per_step():
    """Steps are timed from one synchronisation to the next: after a stage's first step, every
    STATS_WINDOW steps and when the stage ends; every step counts once and the figures add up."""
    n = 2 * STATS_WINDOW + 50  # the first step, two full windows and a last, shorter one
    clock = CountingClock()
    stats = StageStats(True, clock)
    _run(stats, lambda step: "rgb" if step < n else "instance", n + 1)
    rgb = stats.stages["rgb"]
    # rgb: start, first step, two windows, end; instance: start, first step
    assert rgb["steps"] == n and clock.calls == 1 + 1 + 2 + 1 + 1 + 1
    assert rgb["first_step_ms"] == pytest.approx(1000.0)
    assert rgb["first_step_ms"] + (n - 1) * rgb["ms_per_step"] == pytest.approx(1000 * rgb["seconds"], rel=1e-9)
    assert stats.stages["instance"]["steps"] == 1


def test_write_at_the_end_closes_the_last_window(tmp_path):
    """The end of training writes every stage, the open window included, with the language summary."""
    stats = StageStats(True, CountingClock())
    stats.run_dir = tmp_path
    _run(stats, lambda step: "rgb", 10)
    stats.write({"num_bound_leaves": 3})
    data = json.loads((tmp_path / "stage_stats.json").read_text())
    assert data["stages"]["rgb"]["steps"] == 10 and data["language"] == {"num_bound_leaves": 3}


def test_disabled_records_nothing(tmp_path):
    clock = CountingClock()
    stats = StageStats(False, clock)
    stats.run_dir = tmp_path
    _run(stats, lambda step: "rgb", 5)
    stats.write({})
    assert clock.calls == 0 and stats.stages == {} and not (tmp_path / "stage_stats.json").exists()
