"""A query session: the text encoder chosen for a trained model, and the active query it shows.

Used by the viewer controls, the ``oig-query`` command, ``oig-export`` and ``ns-eval``. The text
encoder is, in this order: an explicit table (``--text-embeddings``), the model's
``text_embeddings`` option, ``<data>/text_embeddings.json`` when the scene ships one (LangSplat-style
and synthetic scenes), else the text tower of the open_clip model that made the image features.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional, Sequence

import torch
from torch import Tensor

from oig_nerfstudio.preprocess.per_image import PreprocessConfig
from oig_nerfstudio.query.field import (
    ActiveQuery,
    QueryConfig,
    QueryError,
    QueryResult,
    TextEncoder,
    label_points,
    leaf_mean_features,
    mask_consistent,
    query_leaves,
    reference_leaf_numbers,
)


def encoder_for_model(model, data_dir: Optional[Path] = None, table: Optional[Path] = None,
                      preprocess: Optional[PreprocessConfig] = None) -> TextEncoder:
    """The text encoder that matches the model's language embeddings (see module docstring).

    Args:
        model: the trained model (its ``text_embeddings`` option and device).
        data_dir: the scene's data folder (where a ``text_embeddings.json`` may lie).
        table: an explicit text-embedding table; overrides everything else.
        preprocess: the preprocessing config that made the image features (which CLIP model); default:
            the default CLIP model.
    """
    explicit = table if table is not None else getattr(model.config, "text_embeddings", None)
    if explicit is not None:
        return TextEncoder.from_table(Path(explicit))  # a missing file is a clear QueryError
    if data_dir is not None and (Path(data_dir) / "text_embeddings.json").exists():
        return TextEncoder.from_table(Path(data_dir) / "text_embeddings.json")
    pre = preprocess if preprocess is not None else PreprocessConfig()
    return TextEncoder.from_clip(pre.clip_model, pre.clip_pretrained, device=model.device,
                                 random_weights=pre.random_weights, checkpoint=pre.clip_checkpoint)


def what_the_run_lacks(model, mask_source: Optional[str] = None, step: Optional[int] = None,
                       checkpoint_dir: Optional[Path] = None) -> Optional[str]:
    """Why a trained run cannot answer text queries, and what to do (None when it can): said before any text
    encoder is built, so that a run without instances or language never sends its user after CLIP weights.

    Args:
        model: the trained model (its codebook, bound leaves and schedule).
        mask_source: the datamanager's mask source (``none``: trained RGB only).
        step: the checkpoint's step.
        checkpoint_dir: the run's checkpoint folder, named in the resume advice.
    """
    if model.codebook is not None and model.leaf_embeddings is not None and bool(model.leaf_valid.any()):
        return None
    at = f" (its checkpoint is at step {step})" if step is not None else ""
    resume = ("resume it with the command that trained it plus --load-dir "
              f"{checkpoint_dir if checkpoint_dir is not None else '<run>/nerfstudio_models'}, with "
              f"--max-num-iterations {model.schedule.total_steps} if it was cut short")
    if model.codebook is None:
        if mask_source == "none":
            return ("this run has no instances and no language: it was trained RGB only (--pipeline.datamanager."
                    "mask-source none). Train again without that option (the default mask source, auto, reads "
                    "language_features/ or computes SAM masks and CLIP features) to query it in words")
        return (f"this run has no instances yet{at}: they come from the codebook stages (from step "
                f"{model.schedule.start_of('coarse')}) and the language from the last step "
                f"({model.schedule.total_steps - 1}); {resume}")
    if model.leaf_embeddings is None:
        return (f"this run has instances but no language yet{at}: the language is bound at the schedule's last step "
                f"({model.schedule.total_steps - 1}); {resume}")
    return ("no leaf of this run has a language embedding: no leaf matched a mask in enough training views "
            f"(--pipeline.model.min-views {model.config.min_views}); retrain with a lower --pipeline.model.min-views "
            "or a longer instance stage")


def default_query_config(model) -> QueryConfig:
    """The query side's default rule for a model: :meth:`QueryConfig.whole_objects` (the reference rule plus
    the language expansion, beyond the reference) when its language was bound with a coverage overlap
    (``--pipeline.model.association-overlap coverage`` or ``visible_coverage``), whose fragment leaves carry their object's
    language; else the reference's :class:`QueryConfig`. ``ns-eval`` sets its own rule."""
    info = getattr(model, "language_info", None) or {}
    whole = info.get("association_overlap") in ("coverage", "visible_coverage")
    return QueryConfig.whole_objects() if whole else QueryConfig()


class QuerySession:
    """Answers text queries on one trained model and keeps the active one on ``model.query_state``.

    ``config`` (a :class:`~oig_nerfstudio.query.field.QueryConfig`) says how a query picks its leaves;
    it may be replaced at any time. Default (:func:`default_query_config`): the reference's rule, or
    the whole-object selection when the model's language was bound with the coverage overlap.
    """

    def __init__(self, model, encoder: TextEncoder, config: Optional[QueryConfig] = None):
        self.model = model
        self.encoder = encoder
        self._config = config
        self.result: Optional[QueryResult] = None
        self._warned_votes = False

    @property
    def config(self) -> QueryConfig:
        """The rule in use: the one set, else :func:`default_query_config` of the model's current binding."""
        return self._config if self._config is not None else default_query_config(self.model)

    @config.setter
    def config(self, config: Optional[QueryConfig]) -> None:
        self._config = config

    @classmethod
    def for_model(cls, model, data_dir: Optional[Path] = None, table: Optional[Path] = None,
                  preprocess: Optional[PreprocessConfig] = None) -> "QuerySession":
        """A session on a model, with the text encoder chosen from these (see :func:`encoder_for_model`)."""
        return cls(model, encoder_for_model(model, data_dir, table, preprocess))

    @classmethod
    def for_pipeline(cls, pipeline, table: Optional[Path] = None) -> "QuerySession":
        """A session on a pipeline's model, with the text encoder of its data folder and preprocessing."""
        dm = pipeline.datamanager
        return cls.for_model(pipeline.model, Path(dm.config.dataparser.data), table,
                             getattr(dm.config, "preprocess", None))

    def ready(self) -> Optional[str]:
        """None when queries can be answered, else a message saying why not (yet)."""
        m = self.model
        if m.codebook is None:
            return "no instances yet: queries work once the codebook stage has run"
        if m.leaf_embeddings is None or not bool(m.leaf_valid.any()):
            return "no language bound yet: queries work after the last training step (association + aggregation)"
        return None

    @staticmethod
    def lacks(pipeline, step: Optional[int] = None, checkpoint_dir: Optional[Path] = None) -> Optional[str]:
        """:func:`what_the_run_lacks` for a pipeline (its model and mask source)."""
        dm = pipeline.datamanager
        source = getattr(dm, "mask_source", None) or getattr(getattr(dm, "config", None), "mask_source", None)
        return what_the_run_lacks(pipeline.model, source, step, checkpoint_dir)

    @torch.no_grad()
    def query(self, text: str, negatives: Sequence[str] = (), neighbours: Optional[bool] = None,
              threshold: float = 1.0) -> QueryResult:
        """Answer one text; leaves whose relevancy (best = 1) reaches ``threshold`` join the selection."""
        problem = self.ready()
        if problem:
            raise QueryError(problem)
        m = self.model
        book = m.codebook
        emb = self.encoder.encode([text])[0].to(m.device)
        neg = self.encoder.encode(list(negatives)).to(m.device) if negatives else None
        cfg = self.config
        leaf_ids = book.leaf_ids.to(m.device)
        if cfg.neighbour_centers == "raw":
            centers = leaf_mean_features(m.ins_feat.detach(), leaf_ids, book.num_leaves)
        else:
            centers = book.leaf_centers.to(m.device)
        k2 = int(book.fine_centers.shape[1])
        res = query_leaves(
            emb, m.leaf_embeddings, m.leaf_valid, leaf_ids, centers,
            negative_embeddings=neg, neighbours=m.config.query_neighbours if neighbours is None else neighbours,
            config=cfg, leaf_numbers=reference_leaf_numbers(book.leaf_to_coarse, book.leaf_to_fine, k2).to(m.device),
            slots_per_root=k2, text=text,
        )
        if threshold < 1.0:
            finite = torch.isfinite(res.scores) & m.leaf_valid.to(res.scores.device)
            lo, hi = res.scores[finite].min(), res.scores[finite].max()
            rel = torch.where(finite, (res.scores - lo) / (hi - lo).clamp_min(1e-6), torch.zeros_like(res.scores))
            extra = torch.nonzero(rel >= threshold).squeeze(1)
            res.selected_leaves = torch.unique(torch.cat([res.selected_leaves, extra]))
            res.selected = torch.isin(book.leaf_ids.to(m.device), res.selected_leaves)
        if cfg.mask_consistency is not None:
            votes = getattr(m, "gaussian_mask_votes", None)
            if votes is None or votes.shape[0] != res.selected.shape[0]:
                if not self._warned_votes:
                    warnings.warn("mask_consistency is set but this model's language was bound without mask votes "
                                  "(an older checkpoint, or --pipeline.model.mask-votes False): selections are not "
                                  "filtered; bind the language again (oig_nerfstudio.model.language.bind_language, or retrain) "
                                  "to record them", RuntimeWarning, stacklevel=2)
                    self._warned_votes = True
            else:
                res.selected = mask_consistent(res.selected, votes, cfg.mask_consistency, cfg.mask_consistency_min_views)
        return res

    def set_query(self, text: str, negatives: Sequence[str] = (), neighbours: Optional[bool] = None,
                  threshold: float = 1.0) -> QueryResult:
        """Answer a query and make it the one the model renders (relevancy / selection outputs)."""
        res = self.query(text, negatives, neighbours, threshold)
        self.result = res
        self.model.query_state = ActiveQuery(res, res.relevancy, res.selected)
        return res

    def clear(self) -> None:
        self.result = None
        self.model.query_state = None

    @torch.no_grad()
    def label_points(self, texts: Sequence[str]) -> Tensor:
        """Scores [N, T] of every Gaussian against every text (argmax: its label), ScanNet protocol."""
        problem = self.ready()
        if problem:
            raise QueryError(problem)
        m = self.model
        emb = self.encoder.encode(list(texts)).to(m.device)
        return label_points(emb, m.leaf_embeddings, m.leaf_valid, m.codebook.leaf_ids.to(m.device))
