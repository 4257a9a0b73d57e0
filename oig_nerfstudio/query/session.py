"""A query session: the text encoder chosen for a trained model, and the active query it shows.

Used by the viewer controls, the ``oig-query`` command, ``oig-export`` and ``ns-eval``. The text
encoder is, in this order: an explicit table (``--text-embeddings``), the model's
``text_embeddings`` option, ``<data>/text_embeddings.json`` when the scene ships one (LangSplat-style
and synthetic scenes), else the text tower of the open_clip model that made the image features.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import torch
from torch import Tensor

from oig_nerfstudio.query.field import ActiveQuery, QueryError, QueryResult, TextEncoder, label_points, query_leaves


def encoder_for_model(model, data_dir: Optional[Path] = None, table: Optional[Path] = None) -> TextEncoder:
    """The text encoder that matches the model's language embeddings (see module docstring)."""
    dm = model.datamanager
    if data_dir is None and dm is not None:
        data_dir = Path(dm.config.dataparser.data)
    explicit = table if table is not None else getattr(model.config, "text_embeddings", None)
    if explicit is not None:
        return TextEncoder.from_table(Path(explicit))  # a missing file is a clear QueryError
    if data_dir is not None and (Path(data_dir) / "text_embeddings.json").exists():
        return TextEncoder.from_table(Path(data_dir) / "text_embeddings.json")
    pre = dm.config.preprocess if dm is not None else None
    if pre is None:
        from oig_nerfstudio.data.preprocess import PreprocessConfig

        pre = PreprocessConfig()
    return TextEncoder.from_clip(pre.clip_model, pre.clip_pretrained, device=model.device,
                                 random_weights=pre.random_weights, checkpoint=pre.clip_checkpoint)


class QuerySession:
    """Answers text queries on one trained model and keeps the active one on ``model.query_state``."""

    def __init__(self, model, encoder: TextEncoder):
        self.model = model
        self.encoder = encoder
        self.result: Optional[QueryResult] = None

    @classmethod
    def for_model(cls, model, data_dir: Optional[Path] = None, table: Optional[Path] = None) -> "QuerySession":
        return cls(model, encoder_for_model(model, data_dir, table))

    def ready(self) -> Optional[str]:
        """None when queries can be answered, else a message saying why not (yet)."""
        m = self.model
        if m.codebook is None:
            return "no instances yet: queries work once the codebook stage has run"
        if m.leaf_embeddings is None or not bool(m.leaf_valid.any()):
            return "no language bound yet: queries work after the last training step (association + aggregation)"
        return None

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
        res = query_leaves(
            emb, m.leaf_embeddings, m.leaf_valid, book.leaf_ids.to(m.device), book.leaf_centers.to(m.device),
            negative_embeddings=neg, neighbours=m.config.query_neighbours if neighbours is None else neighbours,
            text=text,
        )
        if threshold < 1.0:
            finite = torch.isfinite(res.scores)
            lo, hi = res.scores[finite].min(), res.scores[finite].max()
            rel = torch.where(finite, (res.scores - lo) / (hi - lo).clamp_min(1e-6), torch.zeros_like(res.scores))
            extra = torch.nonzero(rel >= threshold).squeeze(1)
            res.selected_leaves = torch.unique(torch.cat([res.selected_leaves, extra]))
            res.selected = torch.isin(book.leaf_ids.to(m.device), res.selected_leaves)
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
