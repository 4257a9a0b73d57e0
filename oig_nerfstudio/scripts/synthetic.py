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
    """The output folder must be writable, and empty unless ``--overwrite``; ``--labels-output``'s scene folder
    (``<labels-output>/<output's name>``) must lie outside the scene and, unless ``--overwrite``, not exist yet
    (raises :class:`CommandError`)."""
    require_writable_folder(config.output, "--output")
    if config.output.is_dir() and any(config.output.iterdir()) and not config.overwrite:
        raise CommandError(f"--output {config.output} is not empty: pass --overwrite (only the generator's own "
                           "files are replaced) or choose another folder")
    if config.labels_output is not None:
        target = (config.labels_output / config.output.name).resolve()
        scene = config.output.resolve()
        if target == scene or scene in target.parents or target in scene.parents:
            raise CommandError(f"--labels-output {config.labels_output} would put the labels at {target}, which is "
                               f"the scene {scene} or holds it: choose a folder beside the scene (e.g. its parent's "
                               "label/)")
        require_writable_folder(config.labels_output, "--labels-output")
        if target.is_dir() and any(target.iterdir()) and not config.overwrite:
            raise CommandError(f"{target} (--labels-output/<scene name>) already holds files: pass --overwrite to "
                               "replace them, or choose another --labels-output")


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
