"""``oig-query``: ask a trained scene questions in words.

    oig-query --load-config outputs/.../config.yml --text "red ball" --text "blue box"
    oig-query --load-config ... --text teapot --image-out teapot.png --camera-index 3 --ply-out teapot.ply

Prints, for every text, the best leaf with its score, how many leaves and Gaussians are selected and
the runners-up. ``--image-out`` renders the selection (overlaid on the RGB render, and alone) from a
training camera; ``--ply-out`` writes the selected Gaussians as a 3DGS ``.ply``. A text that matches
nothing well still gets an answer, with its low score.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Literal, Optional

from oig_nerfstudio.cli_args import CommandError, parse, require_file, require_writable_file


@dataclass
class QueryCommand:
    """Answer text queries on a trained openinsgaussian run."""

    load_config: Path
    """config.yml of the trained run (as for ns-viewer / ns-eval)."""
    text: List[str] = field(default_factory=list)
    """Query texts (repeat --text for several)."""
    negative: List[str] = field(default_factory=list)
    """Optional negative texts: a leaf's score becomes its similarity to the query minus its best negative similarity."""
    text_embeddings: Optional[Path] = None
    """JSON table text -> embedding (default: the scene's text_embeddings.json, else the CLIP text tower)."""
    neighbours: bool = True
    """Expand the best leaf to close leaves among the top 10 (the reference's expansion)."""
    image_out: Optional[Path] = None
    """Write an image of the selection from a camera (one file per text: <stem>_<n>.png when several texts)."""
    camera_split: Literal["train", "eval"] = "train"
    """Split of the camera used for --image-out."""
    camera_index: int = 0
    """Index of the camera in that split."""
    ply_out: Optional[Path] = None
    """Write the selected Gaussians as a 3DGS .ply (one file per text when several)."""
    top: int = 5
    """How many runners-up leaves to print."""


def _numbered(path: Path, i: int, n: int) -> Path:
    return path if n == 1 else path.with_name(f"{path.stem}_{i}{path.suffix}")


def validate(cmd: QueryCommand) -> None:
    """Check the arguments and paths before anything heavy is imported (raises :class:`CommandError`)."""
    if not cmd.text:
        raise CommandError("give at least one --text (repeat it for several: --text 'red ball' --text 'blue box')")
    if any(not t.strip() for t in cmd.text + cmd.negative):
        raise CommandError("a --text / --negative is empty: give words to look for")
    require_file(cmd.load_config, "--load-config", "the config.yml of a trained run (outputs/<experiment>/openinsgaussian/<time>/config.yml)")
    require_file(cmd.text_embeddings, "--text-embeddings", "a JSON table text -> embedding, or leave it out")
    if cmd.camera_index < 0:
        raise CommandError(f"--camera-index {cmd.camera_index} is negative: give the index of a camera (0, 1, ...)")
    if cmd.top < 0:
        raise CommandError(f"--top {cmd.top} is negative: give how many runners-up to print (0 for none)")
    for flag, path in (("--image-out", cmd.image_out), ("--ply-out", cmd.ply_out)):
        if path is not None:
            for i in range(len(cmd.text)):
                require_writable_file(_numbered(path, i, len(cmd.text)), flag)


def run(cmd: QueryCommand) -> List[dict]:
    validate(cmd)
    import torch
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.utils.rich_utils import CONSOLE

    from oig_nerfstudio.query.field import QueryError
    from oig_nerfstudio.query.session import QuerySession

    config, pipeline, _, step = eval_setup(cmd.load_config, test_mode="test")
    model = pipeline.model
    lacks = QuerySession.lacks(pipeline, step, config.get_checkpoint_dir())
    if lacks:  # said before any text encoder (CLIP weights) is looked for
        raise SystemExit(f"cannot answer: {lacks}")
    try:
        session = QuerySession.for_pipeline(pipeline, table=cmd.text_embeddings)
        answers = []
        for i, text in enumerate(cmd.text):
            res = session.query(text, cmd.negative, neighbours=cmd.neighbours)
            order = torch.argsort(res.scores, descending=True)
            finite = [int(j) for j in order if torch.isfinite(res.scores[j])][: cmd.top + 1]
            answer = {
                "text": text,
                "best_leaf": res.best_leaf,
                "score": res.best_score,
                "selected_leaves": res.selected_leaves.tolist(),
                "selected_gaussians": int(res.selected.sum()),
                "runners_up": [(j, float(res.scores[j])) for j in finite[1:]],
            }
            answers.append(answer)
            CONSOLE.print(
                f"[bold]{text!r}[/bold]: leaf {res.best_leaf} (score {res.best_score:.3f}), "
                f"{len(answer['selected_leaves'])} leaves, {answer['selected_gaussians']} Gaussians; next: "
                + ", ".join(f"leaf {j} {s:.3f}" for j, s in answer["runners_up"])
            )
            if cmd.image_out is not None:
                _write_image(pipeline, session, text, cmd, _numbered(cmd.image_out, i, len(cmd.text)))
            if cmd.ply_out is not None:
                from oig_nerfstudio.scripts.export import export_ply

                path = _numbered(cmd.ply_out, i, len(cmd.text))
                export_ply(model, path, selection=res.selected)
                CONSOLE.print(f"  wrote {int(res.selected.sum())} Gaussians to {path}")
        return answers
    except QueryError as err:
        raise SystemExit(f"cannot answer: {err}") from err


def _write_image(pipeline, session, text: str, cmd: QueryCommand, path: Path) -> None:
    import numpy as np
    import torch
    from PIL import Image

    dm = pipeline.datamanager
    ds = dm.train_dataset if cmd.camera_split == "train" else dm.eval_dataset
    if not 0 <= cmd.camera_index < len(ds):
        raise SystemExit(f"--camera-index {cmd.camera_index} is out of range: the {cmd.camera_split} split has {len(ds)} cameras")
    getattr(dm, "cached_train" if cmd.camera_split == "train" else "cached_eval")  # undistorted cameras
    model = pipeline.model
    session.set_query(text, cmd.negative, neighbours=cmd.neighbours)
    cam = ds.cameras[cmd.camera_index : cmd.camera_index + 1].to(model.device)
    with torch.no_grad():
        out = model.get_outputs_for_camera(cam)
    panels = [out["rgb"], out["selection_overlay"], out.get("selection", torch.ones_like(out["rgb"]))]
    img = torch.cat(panels, dim=1).clamp(0, 1).cpu().numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((img * 255 + 0.5).astype(np.uint8)).save(path)
    session.clear()


def main() -> None:
    run(parse(QueryCommand))


if __name__ == "__main__":
    main()
