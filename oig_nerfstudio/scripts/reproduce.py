"""``oig-reproduce``: the paper's LeRF-OVS and ScanNet tables, scene by scene, beside the published values.

For every scene: ``ns-train`` with the scene's preset (or, with ``--official-runs``, from the official
OpenGaussian / OpenInsGaussian run of that scene: no training stage, language bound at the only step), then
``ns-eval``; the per-scene figures and their mean are printed next to the paper's and written to
``<output>/results.json`` and ``<output>/results.md``. docs/lerf_ovs.md describes the data.

    oig-reproduce lerf-ovs --root lerf_ovs --labels lerf_ovs/label
    oig-reproduce lerf-ovs --root lerf_ovs --official-runs opengaussian_output/lerf
    oig-reproduce scannet --root scannet --official-runs opengaussian_output/scannet
    oig-reproduce lerf-ovs --root R --scenes figurines -- --max-num-iterations 3000 ...   # flags after -- go to ns-train

A scene whose ``<output>/<scene>/eval.json`` exists is not run again (``--rerun`` runs it again).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from oig_nerfstudio.cli_args import CommandError, parse, require_file, require_writable_folder

LERF_SCENES = ("figurines", "ramen", "teatime", "waldo_kitchen")
"""The LeRF-OVS scenes (the official scripts' order: render_lerf_by_text.py's scene_texts)."""
SCANNET_SCENES = ("scene0000_00", "scene0062_00", "scene0070_00", "scene0097_00", "scene0140_00",
                  "scene0200_00", "scene0347_00", "scene0400_00", "scene0590_00", "scene0645_00")
"""The ten ScanNet scenes of the paper (scripts/train_scannet.sh)."""
PAPER_LERF = {
    "figurines": (53.75, 76.79, 58.93),
    "ramen": (26.38, 43.66, 19.72),
    "teatime": (58.55, 77.97, 64.41),
    "waldo_kitchen": (31.78, 50.00, 40.91),
}
"""The paper's per-scene LeRF-OVS figures (appendix table): mIoU, mAcc@0.25, mAcc@0.5, in percent."""
PAPER_LERF_MEAN = (42.62, 62.11, 45.99)
"""The paper's LeRF-OVS mean (its main table: mIoU 42.62, mAcc@0.25 62.11; mAcc@0.5 from the appendix)."""
SCANNET_LISTS = ("19", "15", "10")
"""The class lists of the ScanNet table."""
PAPER_SCANNET = {
    "scene0000_00": {"10": (47.44, 74.69), "15": (40.54, 62.08), "19": (42.30, 61.49)},
    "scene0062_00": {"10": (41.03, 64.76), "15": (29.07, 53.72), "19": (29.23, 53.72)},
    "scene0070_00": {"10": (52.27, 61.00), "15": (38.99, 44.97), "19": (34.98, 40.86)},
    "scene0097_00": {"10": (56.07, 73.21), "15": (34.19, 56.89), "19": (36.20, 56.58)},
    "scene0140_00": {"10": (57.81, 71.34), "15": (34.22, 42.49), "19": (29.85, 37.18)},
    "scene0200_00": {"10": (47.67, 65.54), "15": (43.36, 54.52), "19": (43.41, 54.52)},
    "scene0347_00": {"10": (55.87, 65.16), "15": (40.18, 55.99), "19": (44.67, 59.26)},
    "scene0400_00": {"10": (51.69, 68.65), "15": (40.66, 59.02), "19": (40.67, 59.02)},
    "scene0590_00": {"10": (60.52, 74.45), "15": (45.17, 62.53), "19": (39.52, 56.09)},
    "scene0645_00": {"10": (43.88, 72.69), "15": (35.02, 60.75), "19": (34.16, 65.09)},
}
"""The paper's per-scene ScanNet figures (appendix table): per class list, mIoU and mAcc in percent."""
PAPER_SCANNET_MEAN = {"19": (37.50, 54.38), "15": (38.14, 55.30), "10": (51.42, 69.15)}
"""The paper's ScanNet means (its main table), per class list: mIoU, mAcc in percent."""


@dataclass
class LerfOvsCommand:
    """Train (or start from the official runs) and evaluate the LeRF-OVS scenes; print them beside the paper's values."""

    root: Path
    """Folder of the scene folders (figurines/, ramen/, teatime/, waldo_kitchen/: images/, sparse/0/, language_features/)."""
    labels: Optional[Path] = None
    """The release's label folder (<labels>/<scene>/frame_XXXXX.json, <labels>/<scene>/gt/); default <root>/label."""
    official_runs: Optional[Path] = None
    """Folder of official OpenGaussian / OpenInsGaussian outputs, one per scene (<official-runs>/<scene>/): no training."""
    output: Path = Path("reproduce_lerf_ovs")
    """Folder for the runs, each scene's eval.json, results.json and results.md."""
    scenes: Tuple[str, ...] = LERF_SCENES
    """Scenes to run (each gets --pipeline.model.scene-preset <scene> when it is one of the four)."""
    text_embeddings: Optional[Path] = None
    """Text-embedding table for the queries (e.g. the official assets/text_features_oig.json); default: the CLIP text tower."""
    rerun: bool = False
    """Run a scene again even when <output>/<scene>/eval.json exists."""


@dataclass
class ScanNetCommand:
    """Train (or start from the official runs) and evaluate the ScanNet scenes; print them beside the paper's values."""

    root: Path
    """Folder of the scene folders (scene0000_00/, ...: a nerfstudio or COLMAP layout, or the release's transforms_train.json)."""
    official_runs: Optional[Path] = None
    """Folder of official OpenGaussian / OpenInsGaussian outputs, one per scene (<official-runs>/<scene>/): no training."""
    output: Path = Path("reproduce_scannet")
    """Folder for the runs, each scene's eval.json, results.json and results.md."""
    scenes: Tuple[str, ...] = SCANNET_SCENES
    """Scenes to run."""
    text_embeddings: Optional[Path] = None
    """Text-embedding table for the queries (e.g. the official assets/text_features_oig.json); default: the CLIP text tower."""
    rerun: bool = False
    """Run a scene again even when <output>/<scene>/eval.json exists."""


COMMANDS = {"lerf-ovs": LerfOvsCommand, "scannet": ScanNetCommand}


# --------------------------------------------------------------------------------------------
# arguments
# --------------------------------------------------------------------------------------------
def split_arguments(argv: Sequence[str]) -> Tuple[str, List[str], List[str]]:
    """``[subcommand, own flags..., "--", ns-train flags...]`` -> (subcommand, own flags, ns-train flags)."""
    argv = list(argv)
    usage = f"usage: oig-reproduce {{{', '.join(COMMANDS)}}} --root DIR [options] [-- ns-train flags]"
    if not argv or argv[0] in ("-h", "--help"):
        print(usage + "\n  lerf-ovs: the four LeRF-OVS scenes; scannet: the ten ScanNet scenes (oig-reproduce TABLE --help)")
        raise SystemExit(0 if argv else 2)
    if argv[0] not in COMMANDS:
        raise CommandError(f"unknown table {argv[0]!r}: {usage}")
    rest = argv[1:]
    if "--" in rest:
        i = rest.index("--")
        return argv[0], rest[:i], rest[i + 1 :]
    return argv[0], rest, []


def validate(cmd) -> None:
    """Paths and scene names, before anything runs (raises :class:`CommandError` saying what to pass)."""
    root = Path(cmd.root)
    if not root.is_dir():
        raise CommandError(f"--root {root} is not a folder: pass the folder holding the scene folders")
    if not cmd.scenes:
        raise CommandError("--scenes is empty: name at least one scene")
    missing = [s for s in cmd.scenes if not (root / s).is_dir()]
    if missing:
        raise CommandError(f"--root {root} has no scene folder {', '.join(missing)}; pick the scenes there with --scenes")
    if isinstance(cmd, LerfOvsCommand):
        labels = label_root(cmd)
        lacking = [s for s in cmd.scenes if not any((labels / s).glob("*.json"))]
        if lacking:
            raise CommandError(f"no label JSONs in {', '.join(str(labels / s) for s in lacking)}: pass --labels, the "
                               "release's label folder (label/<scene>/frame_XXXXX.json)")
    if cmd.official_runs is not None:
        lacking = [s for s in cmd.scenes if not (Path(cmd.official_runs) / s).is_dir()]
        if lacking:
            raise CommandError(f"--official-runs {cmd.official_runs} has no run folder {', '.join(lacking)} "
                               "(one output folder per scene, named after it)")
    require_file(cmd.text_embeddings, "--text-embeddings", "a JSON table text -> embedding")
    require_writable_folder(cmd.output, "--output")


def label_root(cmd: LerfOvsCommand) -> Path:
    """The release's label folder: --labels, else <root>/label."""
    return Path(cmd.labels) if cmd.labels is not None else Path(cmd.root) / "label"


def ns_train_arguments(cmd, scene: str, data: Path, extra: Sequence[str] = ()) -> List[str]:
    """The ``ns-train`` command line of one scene (the flags after ``--`` last: they override ours)."""
    out = Path(cmd.output) / scene
    if isinstance(cmd, LerfOvsCommand):
        args = ["openinsgaussian", "--data", str(data)]
        if scene in LERF_SCENES:
            args += ["--pipeline.model.scene-preset", scene]
        args += ["--pipeline.open-vocab-eval.label-path", str(label_root(cmd))]
    else:
        args = ["openinsgaussian-scannet", "--data", str(data)]
        for gt in (out / "ground_truth" / "points3D_labels.npy", Path(cmd.root) / scene / "points3D_labels.npy"):
            if gt.is_file():  # converted from the labels .ply, or the scene's own
                args += ["--pipeline.open-vocab-eval.scannet-labels", str(gt)]
                break
    args += ["--output-dir", str(out / "runs"), "--experiment-name", scene, "--vis", "tensorboard"]
    if cmd.official_runs is not None:
        args += ["--pipeline.model.official-run", str(Path(cmd.official_runs) / scene)]
    if cmd.text_embeddings is not None:
        args += ["--pipeline.open-vocab-eval.text-embeddings", str(cmd.text_embeddings)]
    return args + list(extra)


# --------------------------------------------------------------------------------------------
# one scene
# --------------------------------------------------------------------------------------------
def _binary(name: str) -> str:
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def run_scene(cmd, scene: str, extra: Sequence[str]) -> Dict:
    """Train (or bind from the official run) and evaluate one scene; returns ns-eval's results."""
    from oig_nerfstudio.scripts.schedules import run_ns_train

    out = Path(cmd.output) / scene
    eval_path = out / "eval.json"
    if eval_path.is_file() and not cmd.rerun:
        print(f"  {scene}: the results of an earlier run ({eval_path}; --rerun runs it again)", flush=True)
        return json.loads(eval_path.read_text())["results"]
    data = Path(cmd.root) / scene
    if isinstance(cmd, ScanNetCommand):
        from oig_nerfstudio.scripts.scannet_release import prepare_scannet_scene

        data = prepare_scannet_scene(data, out)
    out.mkdir(parents=True, exist_ok=True)
    what = "binding language to the official run" if cmd.official_runs is not None else "training"
    print(f"  {scene}: ns-train ({what}), log in {out / 'ns-train.log'}", flush=True)
    config = run_ns_train(ns_train_arguments(cmd, scene, data, extra), out / "runs", log=out / "ns-train.log")
    print(f"  {scene}: ns-eval {config}", flush=True)
    proc = subprocess.run([_binary("ns-eval"), "--load-config", str(config), "--output-path", str(eval_path)],
                          capture_output=True, text=True)
    (out / "ns-eval.log").write_text(proc.stdout + "\n" + proc.stderr)
    if proc.returncode != 0 or not eval_path.is_file():
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-6000:])
        raise SystemExit(f"ns-eval failed (exit {proc.returncode}) for {scene}; log in {out / 'ns-eval.log'}")
    return json.loads(eval_path.read_text())["results"]


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------
def _pct(value: Optional[float]) -> str:
    return "-" if value is None else f"{100.0 * float(value):.2f}"


def _mean(values: List[Optional[float]]) -> Optional[float]:
    have = [float(v) for v in values if v is not None]
    return sum(have) / len(have) if have and len(have) == len(values) else None


LERF_KEYS = ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5")


def lerf_table(results: Dict[str, Dict]) -> str:
    """Markdown: per scene and the mean, ours beside the paper's (percent)."""
    head = "| scene | mIoU | paper | mAcc@0.25 | paper | mAcc@0.5 | paper | ground truth |\n|---|---|---|---|---|---|---|---|"
    rows = [head]
    ours = {k: [results[s].get(k) for s in results] for k in LERF_KEYS}
    for scene, r in results.items():
        paper = PAPER_LERF.get(scene, (None, None, None))
        cells = [c for k, p in zip(LERF_KEYS, paper) for c in (_pct(r.get(k)), "-" if p is None else f"{p:.2f}")]
        rows.append(f"| {scene} | " + " | ".join(cells) + f" | {r.get('lerf_ovs_ground_truth', '-')} |")
    known = [s for s in results if s in PAPER_LERF]
    if set(results) == set(LERF_SCENES):
        paper_mean = PAPER_LERF_MEAN
    else:  # the mean of the paper's per-scene values over the scenes run
        paper_mean = tuple(_mean([PAPER_LERF[s][i] for s in known]) if known else None for i in range(3))
    cells = [c for k, p in zip(LERF_KEYS, paper_mean)
             for c in (_pct(_mean(ours[k])), "-" if p is None else f"{p:.2f}")]
    rows.append(f"| **mean of {len(results)}** | " + " | ".join(cells) + " | |")
    return "\n".join(rows)


def scannet_table(results: Dict[str, Dict]) -> str:
    """Markdown: per scene and the mean (the official figure: the mean of per-scene figures), per class list."""
    cols = [(n, m) for n in SCANNET_LISTS for m in ("miou", "macc")]
    head = "| scene | " + " | ".join(f"{n} {'mIoU' if m == 'miou' else 'mAcc'} | paper" for n, m in cols)
    rows = [head + " |", "|---|" + "---|---|" * len(cols)]
    for scene, r in results.items():
        paper = PAPER_SCANNET.get(scene, {})
        cells = []
        for n, m in cols:
            p = paper.get(n)
            cells += [_pct(r.get(f"scannet{n}_{m}")), "-" if p is None else f"{p[0 if m == 'miou' else 1]:.2f}"]
        rows.append(f"| {scene} | " + " | ".join(cells) + " |")
    full = set(results) == set(SCANNET_SCENES)
    cells = []
    for n, m in cols:
        ours = _mean([r.get(f"scannet{n}_{m}") for r in results.values()])
        known = [s for s in results if s in PAPER_SCANNET]
        i = 0 if m == "miou" else 1
        p = PAPER_SCANNET_MEAN[n][i] if full else (_mean([PAPER_SCANNET[s][n][i] for s in known]) if known else None)
        cells += [_pct(ours), "-" if p is None else f"{p:.2f}"]
    rows.append(f"| **mean of {len(results)}** | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def run(name: str, cmd, extra: Sequence[str]) -> Dict[str, Dict]:
    """Every scene of ``cmd``, then the table (printed, and written to results.md / results.json)."""
    validate(cmd)
    print(f"oig-reproduce {name}: {len(cmd.scenes)} scene(s) -> {cmd.output}", flush=True)
    results = {scene: run_scene(cmd, scene, extra) for scene in cmd.scenes}
    table = lerf_table(results) if name == "lerf-ovs" else scannet_table(results)
    keys = LERF_KEYS + ("lerf_ovs_num_queries", "lerf_ovs_ground_truth") if name == "lerf-ovs" else tuple(
        f"scannet{n}_{m}" for n in SCANNET_LISTS for m in ("miou", "macc"))
    summary = {scene: {k: r.get(k) for k in keys} for scene, r in results.items()}
    out = Path(cmd.output)
    (out / "results.json").write_text(json.dumps({"table": name, "scenes": summary}, indent=1))
    (out / "results.md").write_text(table + "\n")
    print(table, flush=True)
    problems = {s: r.get("open_vocab_problems") for s, r in results.items() if r.get("open_vocab_problems")}
    for scene, listed in problems.items():
        print(f"  {scene}: {len(listed)} evaluation problem(s), listed under open_vocab_problems in its eval.json")
    return summary


def main(argv: Optional[Sequence[str]] = None) -> None:
    name, own, extra = split_arguments(sys.argv[1:] if argv is None else argv)
    cmd = parse(COMMANDS[name], own, prog=f"oig-reproduce {name}")
    run(name, cmd, extra)


if __name__ == "__main__":
    main()
