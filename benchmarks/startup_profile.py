"""Where a process's start-up goes: a py-spy raw profile (``py-spy record --idle -f raw``) summed per frame.

    python benchmarks/startup_profile.py PROFILE.raw --rate 50 [--until Trainer.train_iteration] [--top 60]

Every sample is a stack of the process's threads at one instant (``--idle`` keeps the waiting ones, so blocking
calls count at their wall time). Samples of threads other than the main one and samples inside ``--until`` (the
training steps) are left out; each frame's inclusive seconds are then the samples that hold it, divided by the
sampling rate. Prints the total start-up seconds sampled and the frames that hold the most of them.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path


def summarise(lines, rate: float, until: str, top: int):
    inclusive: collections.Counter = collections.Counter()
    total = 0
    for line in lines:
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        if any("Thread._bootstrap" in f or "spawn_main" in f for f in frames):  # another thread, a child
            continue
        if until and any(until in f for f in frames):
            continue
        n = int(count)
        total += n
        if frames[0].startswith(("process ", "thread ")):  # --subprocesses / --threads name the sampled one first
            frames = frames[1:]
        for frame in set(frames):
            inclusive[frame] += n
    rows = [(c / rate, f) for f, c in inclusive.most_common() if "<frozen importlib" not in f][:top]
    return total / rate, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="py-spy's raw output (record -f raw)")
    parser.add_argument("--rate", type=float, default=50.0, help="the samples per second py-spy took (-r)")
    parser.add_argument("--until", default="Trainer.train_iteration", help="a frame whose samples are left out")
    parser.add_argument("--top", type=int, default=60, help="how many frames to print")
    args = parser.parse_args()
    total, rows = summarise(args.profile.read_text().splitlines(), args.rate, args.until, args.top)
    print(f"start-up sampled: {total:.1f} s (main thread, outside {args.until or 'nothing'})")
    for seconds, frame in rows:
        print(f"{seconds:8.2f} s  {frame[:160]}")


if __name__ == "__main__":
    main()
