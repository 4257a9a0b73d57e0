"""``oig-synthetic``: write a synthetic scene with known ground truth (stand-in embeddings, not CLIP features).

    oig-synthetic --output data/synthetic                    # tiny: 24 views at 96x72, quick on a CPU
    oig-synthetic --output data/room --walls --layout colmap # a floor, walls and 4 objects

The arguments and the output folder are checked before torch is imported, so a typo fails at once;
:mod:`oig_nerfstudio.synthetic.scene` documents the scene and its files.
"""

from __future__ import annotations

import json

from oig_nerfstudio.cli_args import CommandError, parse, require_writable_folder
from oig_nerfstudio.synthetic.config import SyntheticSceneConfig


def validate(config: SyntheticSceneConfig) -> None:
    """The output folder must be writable, and empty unless ``--overwrite`` (raises :class:`CommandError`)."""
    require_writable_folder(config.output, "--output")
    if config.output.is_dir() and any(config.output.iterdir()) and not config.overwrite:
        raise CommandError(f"--output {config.output} is not empty: pass --overwrite (only the generator's own "
                           "files are replaced) or choose another folder")


def main() -> None:
    """CLI entry point (``oig-synthetic``)."""
    config = parse(SyntheticSceneConfig)  # the config checks its values as it is built
    validate(config)
    from rich.console import Console

    from oig_nerfstudio.synthetic.scene import STAND_IN_NOTE, make_synthetic_scene

    try:
        out = make_synthetic_scene(config)
    except (ValueError, OSError) as err:
        raise CommandError(str(err)) from err
    meta = json.loads((out / "scene.json").read_text())
    Console().print(
        f"[bold green]Synthetic scene[/bold green] written to {out} ({config.layout} layout)\n"
        f"  {config.num_views} views at {config.width}x{config.height}, {meta['num_points']} seed points, "
        f"{meta['num_label_frames']} labelled frames, {meta['num_corrupted_rows']} corrupted mask rows\n"
        f"  classes: {', '.join(meta['classes'])}\n"
        f"  [yellow]note:[/yellow] {STAND_IN_NOTE}"
    )


if __name__ == "__main__":
    main()
