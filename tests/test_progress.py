"""Progress of long loops (oig_nerfstudio/progress.py): a rich bar on a terminal, plain lines in a log."""

import io
import re

import pytest
from rich.console import Console

from oig_nerfstudio.progress import LoopProgress, format_duration, loop_progress


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _log_console():
    buf = io.StringIO()
    return Console(file=buf, force_terminal=False, width=200), buf


def test_plain_lines_every_tenth_with_rate_and_time_left():
    console, buf = _log_console()
    clock = Clock()
    with LoopProgress(console=console, unit="views", clock=clock) as bar:
        task = bar.add_task("Association: views", total=40)
        for _ in range(40):
            clock.t += 1.0
            bar.advance(task)
    lines = buf.getvalue().splitlines()
    assert lines[0] == "Association: views: 0/40 views"
    assert lines[1] == "Association: views: 4/40 views (10%) after 4.0 s, 1.00 views/s, about 36 s left"
    assert len(lines) == 1 + 9 + 1  # start, 10% ... 90%, end
    assert lines[-1] == "Association: views: done, 40/40 views in 40 s (1.00 views/s)"


def test_a_slow_loop_prints_every_thirty_seconds_and_a_fast_one_only_start_and_end():
    console, buf = _log_console()
    clock = Clock()
    with LoopProgress(console=console, unit="images", clock=clock) as bar:
        task = bar.add_task("Preprocessing", total=1000)
        for _ in range(5):
            clock.t += 31.0
            bar.advance(task)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1 + 5 + 1  # start, one per 31 s step, "stopped at" (the loop ended early)
    assert "5/1000 images (0%) after 2 min 35 s, 0.03 images/s, about 8 h 34 min left" in lines[-2]
    assert lines[-1].startswith("Preprocessing: stopped at 5/1000 images in 2 min 35 s")

    console, buf = _log_console()
    clock = Clock()
    with loop_progress("Fast", 100, console=console, clock=clock) as advance:
        for _ in range(100):
            clock.t += 0.01
            advance()
    assert buf.getvalue().splitlines() == ["Fast: 0/100", "Fast: done, 100/100 in 1.0 s (100.00/s)"]


def test_update_sets_total_and_description_as_rich_does():
    console, buf = _log_console()
    clock = Clock()
    with LoopProgress(console=console, clock=clock) as bar:
        task = bar.add_task("mapping", total=10)
        clock.t = 5.0
        bar.update(task, completed=3, total=3, description="mapping: 3 of 10 photos placed")
    assert buf.getvalue().splitlines()[-1] == "mapping: 3 of 10 photos placed: done, 3/3 in 5.0 s (0.60/s)"


def test_a_terminal_gets_the_rich_bar_and_no_plain_lines():
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=100)
    with loop_progress("Association: views", 3, console=console, unit="views", transient=False) as advance:
        for _ in range(3):
            advance()
    text = buf.getvalue()
    assert "3/3" in text and "views/s" not in text and "done," not in text
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=100)
    with loop_progress("hidden", 3, console=console, bar_on_terminal=False) as advance:
        advance(3)
    assert buf.getvalue() == ""  # a background process shows no bar on a terminal


def test_disabled_shows_nothing():
    console, buf = _log_console()
    with loop_progress("x", 5, enabled=False, console=console) as advance:
        advance(5)
    assert buf.getvalue() == ""


@pytest.mark.parametrize("seconds,text", [(0.44, "0.4 s"), (12.4, "12 s"), (59, "59 s"), (65, "1 min 05 s"), (3725, "1 h 02 min")])
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


def test_ns_train_logs_plain_progress_when_stdout_is_not_a_terminal(trained_run):
    """The tiny run's ns-train wrote to a pipe (conftest keeps its output as ns-train.log): the association's
    loops printed plain progress lines."""
    log = (trained_run.parent / "ns-train.log").read_text()
    assert re.search(r"Association: views: 0/\d+", log), log[-3000:]
    assert re.search(r"Association: views: done, (\d+)/\1 in [\d.]+ s \([\d.]+/s\)", log), log[-3000:]
