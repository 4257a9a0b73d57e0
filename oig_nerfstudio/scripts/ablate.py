"""``oig-ablate``: the paper's ablations on one trained run, without retraining.

The language binding is redone for every setting from the cached per-mask features: fusion alpha in
0, 0.2, 0.4, 0.6, 0.8, 1 (local only ... context only; the paper's appendix table) and aggregation
``mean`` / ``attention`` (Table 4's 2x2 grid: local-only or combined features x mean or attention),
each scored with the LeRF-OVS protocol (and the ScanNet one where the scene has point labels). The
segmentation (codebook, association) is the trained one; only the features bound to the leaves
change. Writes ``<output>.md`` and ``<output>.json``.

    oig-ablate --load-config outputs/.../config.yml --output ablation

On a synthetic scene (``oig-synthetic``) the features are stand-ins (see the generator's
``stand_in_context``): the table then shows that the machinery works, not the paper's findings.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List, Tuple

from oig_nerfstudio.cli_args import CommandError, parse, require_file, require_writable_file

AGGREGATIONS = ("mean", "attention")
"""The aggregations the language binding knows."""


@dataclass
class AblateCommand:
    """Re-bind language for several fusion alphas and aggregations and score each."""

    load_config: Path
    """config.yml of the trained run."""
    output: Path = Path("ablation")
    """Output stem: writes <output>.md and <output>.json."""
    alphas: Tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    """Fusion alphas to bind with (0 = local only, 1 = context only); repeat the flag or list them: --alphas 0 0.5 1."""
    aggregations: Tuple[str, ...] = AGGREGATIONS
    """Aggregations to bind with (mean, attention)."""


def validate(cmd: AblateCommand) -> None:
    """Check the arguments and paths before anything heavy is imported (raises :class:`CommandError`)."""
    require_file(cmd.load_config, "--load-config", "the config.yml of a trained run (outputs/<experiment>/openinsgaussian/<time>/config.yml)")
    if not cmd.alphas:
        raise CommandError("--alphas is empty: give at least one fusion alpha in [0, 1]")
    bad = [a for a in cmd.alphas if not 0.0 <= a <= 1.0]  # NaN fails both comparisons
    if bad:
        raise CommandError(f"--alphas {' '.join(map(str, bad))}: a fusion alpha lies in [0, 1]")
    if not cmd.aggregations:
        raise CommandError(f"--aggregations is empty: give one or more of {', '.join(AGGREGATIONS)}")
    unknown = [a for a in cmd.aggregations if a not in AGGREGATIONS]
    if unknown:
        raise CommandError(f"--aggregations {' '.join(unknown)}: unknown; choose from {', '.join(AGGREGATIONS)}")
    for suffix in (".md", ".json"):
        require_writable_file(Path(f"{cmd.output}{suffix}"), "--output")


def run(cmd: AblateCommand) -> List[dict]:
    validate(cmd)
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.utils.rich_utils import CONSOLE

    from oig_nerfstudio.eval.open_vocab import evaluate_lerf_ovs, evaluate_scannet

    _, pipeline, _, _ = eval_setup(cmd.load_config, test_mode="val")  # val: masks and features loaded
    model, dm = pipeline.model, pipeline.datamanager
    cfg = pipeline.config.open_vocab_eval
    dm.prepare_masks()
    has_split = dm.train_context_features is not None and dm.train_local_features is not None
    alphas = list(cmd.alphas) if has_split else [None]
    if not has_split:
        CONSOLE.log("[yellow]these features come fused (LangSplat layout without _local/_context): only the "
                    "aggregation is ablated")
    from oig_nerfstudio.model.language import associate_leaves
    from oig_nerfstudio.model.language import bind_language

    # the segmentation is fixed: associate once (a lifted run's matches come from its lifting)
    assoc = None if getattr(model, "lift_matches", None) is not None else associate_leaves(model, dm, fast=True)
    rows = []
    for alpha in alphas:
        if alpha is not None:
            dm.set_fusion_alpha(alpha)
        for agg in cmd.aggregations:
            bind_language(model, dm, aggregation=agg, association=assoc)
            res = evaluate_lerf_ovs(pipeline, cfg)
            sc = evaluate_scannet(pipeline, cfg)
            row = {"alpha": alpha, "aggregation": agg, **{k: v for k, v in res.metrics.items() if k != "per_query"},
                   **sc.metrics, "bound_leaves": int(model.leaf_valid.sum()),
                   "mean_best_cosine": _mean_best_cosine(pipeline, res.metrics.get("per_query", []))}
            rows.append(row)
            CONSOLE.print(f"alpha {alpha} {agg:9s} " + ", ".join(
                f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float) and k != "alpha"))
    _write(cmd.output, rows, cmd)
    return rows


def _mean_best_cosine(pipeline, per_query) -> float:
    """Mean, over the evaluated categories, of the cosine between the text and its best leaf: how
    cleanly the language is bound, even where the selection (and so the IoU) does not change."""
    from oig_nerfstudio.query.session import QuerySession

    texts = sorted({q["category"] for q in per_query})
    if not texts:
        return float("nan")
    session = QuerySession.for_pipeline(pipeline)
    return float(sum(session.query(t).best_score for t in texts) / len(texts))


def _write(stem: Path, rows: List[dict], cmd: AblateCommand) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.json").write_text(json.dumps({"config": str(cmd.load_config), "rows": rows}, indent=1))
    keys = [k for k in ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5", "mean_best_cosine")
            if any(k in r for r in rows)]
    keys += sorted({k for r in rows for k in r if k.startswith("scannet")})
    lines = [f"Ablation of `{cmd.load_config}` (language re-bound, no retraining)", "",
             "| alpha | aggregation | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for r in rows:
        a = "fused" if r["alpha"] is None else f"{r['alpha']:.1f}"
        lines.append(f"| {a} | {r['aggregation']} | " + " | ".join(
            f"{100 * r[k]:.2f}" if isinstance(r.get(k), float) else "-" for k in keys) + " |")
    lines += ["", "Figures in percent. alpha 0 = local (crop) features only, 1 = context features only. "
              "mean_best_cosine: mean cosine between each evaluated category's text and its best leaf."]
    Path(f"{stem}.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    run(parse(AblateCommand))


if __name__ == "__main__":
    main()
