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


def test_each_process_notes_its_start_up_once():
    """The first step of a process notes the process's age (its start-up); later steps and stages add nothing,
    and a resumed run (its notes from the checkpoint) appends its own start-up to the first process's."""
    ages = iter([12.5, 30.25])
    stats = StageStats(True, CountingClock(), process_age=lambda: next(ages))
    _run(stats, lambda step: "rgb" if step < 2 else "instance", 4)
    assert stats.notes["startup_seconds"] == [12.5]
    resumed = StageStats(True, CountingClock(), process_age=lambda: next(ages))
    resumed.notes = dict(stats.notes)  # what load_state_dict restores
    _run(resumed, lambda step: "instance", 3)
    assert resumed.notes["startup_seconds"] == [12.5, 30.25]
    assert stats.notes["startup_seconds"] == [12.5]  # the first process's notes are not shared


def test_no_start_up_note_where_the_platform_gives_no_process_age():
    stats = StageStats(True, CountingClock(), process_age=lambda: None)
    _run(stats, lambda step: "rgb", 2)
    assert "startup_seconds" not in stats.notes


def test_process_age_counts_from_the_process_start():
    """A fresh interpreter that sleeps 1 s before asking reports at least that (and not the machine's uptime)."""
    import subprocess
    import sys

    from oig_nerfstudio.model.stage_stats import process_age_seconds

    if process_age_seconds() is None:
        pytest.skip("this platform gives no process start time")
    code = ("import time; time.sleep(1.0); from oig_nerfstudio.model.stage_stats import process_age_seconds; "
            "print(process_age_seconds())")
    age = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert 1.0 <= age < 60.0
