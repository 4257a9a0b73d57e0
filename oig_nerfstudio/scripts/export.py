"""``oig-export``: a trained scene as a 3DGS ``.ply`` with its instances, plus the leaf language embeddings.

    oig-export --load-config .../config.yml --output scene.ply
    oig-export --load-config ... --output teapot.ply --query teapot          # only the selection
    oig-export --load-config ... --output labelled.ply --label-text chair --label-text table
    oig-export --load-config ... --output labelled.ply --label-text chair --label-text table --unlabelled nearest

The ``.ply`` holds the standard 3DGS attributes (common Gaussian viewers read it; positions in the
data's original world frame, or nerfstudio's training frame with ``--no-world-frame``, as
``ns-export gaussian-splat`` writes them) plus, per Gaussian, ``ins_feat_0..5`` (the rendered
instance feature), ``coarse_id``, ``leaf_id`` and, with ``--label-text``, ``label`` and
``label_score``: the index of the text its leaf's language matches best (0 for the first
``--label-text``) and that cosine. A Gaussian whose leaf has no language (seen in too few views to
be bound) gets label -1 and score -1; ``--unlabelled nearest`` gives it instead the label and score
of the nearest labelled Gaussian (3D distance between centres), and a column ``label_filled`` (1
for those). The header's comments and the command's summary say how many Gaussians got no label of
their own. Beside it, ``<output>.leaves.npz`` holds the leaf embeddings, their view counts,
validity, codebook centres and the texts used for labels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Literal, Optional, Sequence

from oig_nerfstudio.cli_args import CommandError, parse, require_file, require_writable_file


@dataclass
class ExportCommand:
    """Export a trained openinsgaussian run as a 3DGS .ply with instance attributes."""

    load_config: Path
    """config.yml of the trained run."""
    output: Path = Path("openinsgaussian.ply")
    """The .ply to write (the leaf embeddings go to <output>.leaves.npz)."""
    query: Optional[str] = None
    """Only export the Gaussians selected by this text."""
    label_text: List[str] = field(default_factory=list)
    """Label every Gaussian with the best of these texts (repeat the flag); -1 where its leaf has no language."""
    unlabelled: Literal["none", "nearest"] = "none"
    """Gaussians whose leaf has no language: 'none' gives them label -1; 'nearest' the label of the nearest labelled Gaussian (3D)."""
    text_embeddings: Optional[Path] = None
    """JSON table text -> embedding (default: the scene's text_embeddings.json, else the CLIP text tower)."""
    world_frame: bool = True
    """Write positions in the data's original frame (undo nerfstudio's dataparser transform); False keeps the training frame."""


def export_ply(model, path: Path, selection=None, labels=None, label_scores=None, world_frame: bool = True,
               transform=None, scale: Optional[float] = None, label_filled=None, comments: Sequence[str] = ()) -> int:
    """Write the model's Gaussians (optionally a selection) with instance attributes; returns the count.

    ``labels`` / ``label_scores`` [N] (-1: no label), ``label_filled`` [N] bool (labels lent by the nearest
    labelled Gaussian) and ``comments`` (header lines) come from :func:`label_gaussians`."""
    import torch

    from oig_nerfstudio.model.gaussian_io import GAUSSIAN_KEYS, untransform_gaussians, write_3dgs_ply

    p = {k: model.gauss_params[k].detach().cpu() for k in GAUSSIAN_KEYS}
    if world_frame:
        if transform is None:  # the dataparser's transform, which the model got with its metadata
            meta = model.kwargs.get("metadata") or {}
            if "dataparser_transform" not in meta:
                raise ValueError("the model has no dataparser transform: pass transform= and scale=, or world_frame=False")
            transform, scale = meta["dataparser_transform"], meta["dataparser_scale"]
        p = untransform_gaussians(p, transform, float(scale))
    extra = {"ins_feat": model.rendered_instance_features().detach().cpu()}
    book = model.codebook
    if book is not None:
        extra["coarse_id"] = book.coarse_ids.cpu().to(torch.int32)
        if book.has_fine:
            extra["leaf_id"] = book.leaf_ids.cpu().to(torch.int32)
    if labels is not None:
        extra["label"] = labels.cpu().to(torch.int32)
        extra["label_score"] = label_scores.cpu().float()
        if label_filled is not None:
            extra["label_filled"] = label_filled.cpu().to(torch.int32)
    if selection is not None:
        sel = selection.cpu()
        p = {k: v[sel] for k, v in p.items()}
        extra = {k: v[sel] for k, v in extra.items()}
    write_3dgs_ply(path, p, extra, comments=comments)
    return int(p["means"].shape[0])


def label_gaussians(model, scores, texts: Sequence[str], unlabelled: str = "none", selection=None) -> dict:
    """Labels of every Gaussian from its scores against ``texts`` [N, T]
    (:meth:`~oig_nerfstudio.query.session.QuerySession.label_points`), as ``oig-export --label-text`` writes them;
    the counts of the comments and the summary are over ``selection`` [N] bool when given (the exported ones).

    Returns:
        ``labels`` [N] (-1: none), ``label_scores`` [N], ``label_filled`` [N] bool or None (with
        ``unlabelled="nearest"``), ``comments`` (the PLY header's lines) and ``summary`` (one line).
    """
    from oig_nerfstudio.query.field import nearest_labelled, point_labels

    bound = model.leaf_valid.to(scores.device)[model.codebook.leaf_ids.to(scores.device)]
    labels, best = point_labels(scores, bound)
    counted = bound if selection is None else bound[selection.to(bound.device)]
    n, own = int(counted.numel()), int(counted.sum())
    names = "; ".join(f"{i}={t}" for i, t in enumerate(texts))
    comments = [f"label: index of the --label-text its leaf's language matches best ({names}); "
                "label_score: that cosine"]
    filled = None
    if unlabelled == "nearest" and not bool(bound.all()):
        source = nearest_labelled(model.means.detach().to(scores.device), bound)
        filled = ~bound
        labels, best = labels[source], best[source]  # a labelled Gaussian is its own nearest
        comments.append(f"label_filled: {n - own} of {n} Gaussians have no language of their own (their leaf was "
                        "not bound) and took the label and score of the nearest labelled Gaussian")
        summary = (f"{own} of {n} Gaussians labelled by their leaf's language, {n - own} by the nearest labelled "
                   "Gaussian (label_filled 1)")
    elif unlabelled in ("none", "nearest"):
        comments.append(f"label -1: {n - own} of {n} Gaussians have no label (their leaf has no language: seen "
                        "in too few views to be bound)")
        summary = f"{own} of {n} Gaussians labelled, {n - own} without a label (label -1: their leaf has no language"
        summary += "; --unlabelled nearest gives each the label of the nearest labelled Gaussian)" if n > own else ")"
    else:
        raise ValueError(f"unlabelled must be 'none' or 'nearest', got {unlabelled!r}")
    return {"labels": labels, "label_scores": best, "label_filled": filled, "comments": comments,
            "summary": summary}


def save_leaves(model, path: Path, texts: Optional[List[str]] = None) -> None:
    """The leaf language embeddings and codebook next to an exported .ply (npz)."""
    import numpy as np

    book = model.codebook
    data = {}
    if model.leaf_embeddings is not None:
        data.update(embeddings=model.leaf_embeddings.cpu().numpy(), num_views=model.leaf_num_views.cpu().numpy(),
                    valid=model.leaf_valid.cpu().numpy())
    if book is not None and book.has_fine:
        data.update(leaf_centers=book.leaf_centers.cpu().numpy(), leaf_to_coarse=book.leaf_to_coarse.cpu().numpy())
    if texts:
        data["label_texts"] = np.array(texts)
    np.savez(path, **data)


def validate(cmd: ExportCommand) -> None:
    """Check the arguments and paths before anything heavy is imported (raises :class:`CommandError`)."""
    require_file(cmd.load_config, "--load-config", "the config.yml of a trained run (outputs/<experiment>/openinsgaussian/<time>/config.yml)")
    require_file(cmd.text_embeddings, "--text-embeddings", "a JSON table text -> embedding, or leave it out")
    if cmd.query is not None and not cmd.query.strip():
        raise CommandError("--query is empty: give the words to select, or leave it out to export everything")
    if any(not t.strip() for t in cmd.label_text):
        raise CommandError("a --label-text is empty: give the words of each label")
    if len(set(cmd.label_text)) != len(cmd.label_text):
        raise CommandError(f"--label-text repeats a text ({', '.join(cmd.label_text)}): give each label once")
    require_writable_file(cmd.output, "--output")
    require_writable_file(cmd.output.with_suffix(".leaves.npz"), "--output (its leaf embeddings)")


def run(cmd: ExportCommand) -> Path:
    validate(cmd)
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.utils.rich_utils import CONSOLE

    from oig_nerfstudio.query.field import QueryError
    from oig_nerfstudio.query.session import QuerySession

    config, pipeline, _, step = eval_setup(cmd.load_config, test_mode="test")
    model = pipeline.model
    selection, labelled = None, {}
    lacks = QuerySession.lacks(pipeline, step, config.get_checkpoint_dir())
    if lacks and (cmd.query is not None or cmd.label_text):  # said before any text encoder is looked for
        raise SystemExit(f"cannot export by text: {lacks}")
    try:
        if cmd.query is not None or cmd.label_text:
            session = QuerySession.for_pipeline(pipeline, table=cmd.text_embeddings)
            if cmd.query is not None:
                res = session.query(cmd.query)
                selection = res.selected
                CONSOLE.print(f"{cmd.query!r}: leaf {res.best_leaf} (score {res.best_score:.3f}), "
                              f"{int(selection.sum())} Gaussians")
            if cmd.label_text:
                labelled = label_gaussians(model, session.label_points(cmd.label_text), cmd.label_text,
                                           cmd.unlabelled, selection)
    except QueryError as err:
        raise SystemExit(f"cannot export by text: {err}") from err
    n = export_ply(model, cmd.output, selection, labelled.get("labels"), labelled.get("label_scores"),
                   world_frame=cmd.world_frame, label_filled=labelled.get("label_filled"),
                   comments=labelled.get("comments", ()))
    leaves = cmd.output.with_suffix(".leaves.npz")
    save_leaves(model, leaves, cmd.label_text or None)
    CONSOLE.print(f"wrote {n} Gaussians to {cmd.output} and the leaf embeddings to {leaves}", soft_wrap=True)
    if labelled:
        CONSOLE.print(f"labels: {labelled['summary']}", markup=False, soft_wrap=True)
    return cmd.output


def main() -> None:
    run(parse(ExportCommand))


if __name__ == "__main__":
    main()
