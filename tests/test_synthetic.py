"""oig-synthetic's front end (scripts/synthetic.py): arguments and the output folder are checked before torch."""

import subprocess
import sys

import pytest


def _imported(stderr: str) -> set:
    """Modules listed by ``python -X importtime`` (one ``import time: self | cumulative | name`` line each)."""
    return {line.rsplit("|", 1)[1].strip() for line in stderr.splitlines() if line.startswith("import time:")}


@pytest.mark.parametrize("args,code,words", [
    (["--num-objects", "99"], 2, "num_objects=99: choose 1 to 8"),
    (["--width", "4"], 2, "use at least 8x8 pixels"),
    (["--output-is-not-a-flag"], 2, "Unrecognized"),
    ([], 1, "is not empty: pass --overwrite"),
])
def test_bad_arguments_fail_before_torch_is_imported(args, code, words, tmp_path):
    out = tmp_path / "full"
    out.mkdir()
    (out / "mine.txt").write_text("x")
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "oig_nerfstudio.scripts.synthetic",
                           "--output", str(out), *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == code, proc.stderr[-3000:]
    said = "\n".join(line for line in proc.stderr.splitlines() if not line.startswith("import time:"))
    assert words in said, said[-3000:]
    imported = _imported(proc.stderr)
    assert "tyro" in imported and "torch" not in imported and "numpy" not in imported


def test_labels_output_must_lie_outside_the_scene_and_not_replace_labels(tmp_path):
    """--labels-output puts the labels at <labels-output>/<scene name>: never the scene or a folder holding it,
    and never over existing labels without --overwrite."""
    from oig_nerfstudio.cli_args import CommandError
    from oig_nerfstudio.scripts.synthetic import validate
    from oig_nerfstudio.synthetic.config import SyntheticSceneConfig

    scene = tmp_path / "data" / "syn"
    with pytest.raises(CommandError, match="is the scene"):
        validate(SyntheticSceneConfig(output=scene, labels_output=tmp_path / "data"))
    nested = tmp_path / "syn" / "syn"
    with pytest.raises(CommandError, match="holds it"):
        validate(SyntheticSceneConfig(output=nested, labels_output=tmp_path))
    labels = tmp_path / "label"
    (labels / "syn").mkdir(parents=True)
    (labels / "syn" / "frame_00000.json").write_text("{}")
    with pytest.raises(CommandError, match="already holds files"):
        validate(SyntheticSceneConfig(output=scene, labels_output=labels))
    validate(SyntheticSceneConfig(output=scene, labels_output=labels, overwrite=True))
    validate(SyntheticSceneConfig(output=scene, labels_output=tmp_path / "other"))
