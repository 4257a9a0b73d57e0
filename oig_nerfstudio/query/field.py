"""The query field (METHOD.md §6): text -> embedding -> leaves -> Gaussians.

- :class:`TextEncoder` turns texts into unit embeddings, either with the same open_clip model that
  made the mask features (its text tower) or from a precomputed table (a JSON object mapping each
  text to its vector, as LangSplat-style scenes ship), for scenes whose features came from elsewhere;
- :func:`query_leaves` scores every leaf by the cosine similarity of its language embedding with the
  text, selects the best leaf, optionally expands to neighbouring leaves (among the top 10, those
  whose codebook centres lie within ``neighbour_distance`` of the best one's, the reference's
  expansion), and gives a per-Gaussian relevancy (its leaf's score) and selection mask;
- :func:`label_points` labels every Gaussian with the best of a list of texts (ScanNet protocol).

Negative texts (optional) make a query relative: a leaf's score becomes its similarity to the query
minus its largest similarity to any negative text, so "chair" with negative "table" prefers leaves
that are more chair than table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor


class QueryError(ValueError):
    """A query that cannot be answered as asked; the message says why and what to do."""


class TextEncoder:
    """Texts -> unit embeddings [T, D], from an open_clip model or a precomputed table."""

    def __init__(self, table: Optional[Dict[str, Tensor]] = None, clip_model=None, tokenizer=None, device="cpu"):
        if table is None and clip_model is None:
            raise QueryError("a TextEncoder needs a text-embedding table or an open_clip model")
        self.table = table
        self.clip_model = clip_model
        self.tokenizer = tokenizer
        self.device = device

    @classmethod
    def from_table(cls, path: Path) -> "TextEncoder":
        """A table: a JSON object ``{text: [floats]}``."""
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise QueryError(f"text-embedding table {path} does not exist") from err
        except json.JSONDecodeError as err:
            raise QueryError(f"text-embedding table {path} is not valid JSON ({err})") from err
        if not isinstance(raw, dict) or not raw:
            raise QueryError(f"text-embedding table {path} must be a non-empty JSON object mapping text -> vector")
        table = {}
        for k, v in raw.items():
            t = torch.tensor(v, dtype=torch.float32)
            if t.dim() != 1:
                raise QueryError(f"{path}: the embedding of {k!r} is not a flat list of numbers")
            table[k] = F.normalize(t, dim=0)
        dims = {t.shape[0] for t in table.values()}
        if len(dims) != 1:
            raise QueryError(f"{path}: embeddings of different lengths {sorted(dims)}")
        return cls(table=table)

    @classmethod
    def from_clip(cls, model_name: str, pretrained: Optional[str], device="cpu", random_weights: bool = False,
                  checkpoint: Optional[Path] = None) -> "TextEncoder":
        """The text tower of an open_clip model (the one that made the image features)."""
        from oig_nerfstudio.data.clip_features import load_clip

        bundle = load_clip(model_name, pretrained, device=device, random_weights=random_weights, checkpoint=checkpoint)
        import open_clip

        return cls(clip_model=bundle.model if hasattr(bundle, "model") else bundle,
                   tokenizer=open_clip.get_tokenizer(model_name), device=device)

    @property
    def texts(self) -> List[str]:
        return list(self.table) if self.table is not None else []

    @torch.no_grad()
    def encode(self, texts: Sequence[str]) -> Tensor:
        """Unit embeddings of ``texts``. [T, D]"""
        texts = list(texts)
        if not texts:
            raise QueryError("no text to encode")
        if self.table is not None:
            missing = [t for t in texts if t not in self.table]
            if missing:
                near = {m: [k for k in self.table if k.lower() == m.lower()] for m in missing}
                hint = "; ".join(f"{m!r} (did you mean {near[m][0]!r}?)" if near[m] else repr(m) for m in missing)
                raise QueryError(
                    f"no embedding for {hint} in the text-embedding table; it has {len(self.table)} texts, e.g. "
                    f"{', '.join(repr(k) for k in list(self.table)[:5])}"
                )
            return torch.stack([self.table[t] for t in texts])
        tokens = self.tokenizer(texts).to(self.device)
        return F.normalize(self.clip_model.encode_text(tokens).float(), dim=-1)


@dataclass
class QueryResult:
    """The answer to one text query.

    scores [L] (cosine per leaf, -inf for leaves without language), best_leaf, best_score,
    selected_leaves [k], selected [N] bool (Gaussians of the selected leaves), relevancy [N]
    (each Gaussian's leaf score mapped to [0, 1]).
    """

    text: str
    scores: Tensor
    best_leaf: int
    best_score: float
    selected_leaves: Tensor
    selected: Tensor
    relevancy: Tensor


def query_leaves(
    text_embedding: Tensor,
    leaf_embeddings: Tensor,
    leaf_valid: Tensor,
    leaf_ids: Tensor,
    leaf_centers: Optional[Tensor] = None,
    negative_embeddings: Optional[Tensor] = None,
    neighbours: bool = True,
    neighbour_distance: float = 0.1,
    top_k: int = 10,
    text: str = "",
) -> QueryResult:
    """Select the leaves (and Gaussians) answering one text query.

    Args:
        text_embedding: unit text embedding. [D]
        leaf_embeddings: language embedding per leaf (unit, or 0 when unbound). [L, D]
        leaf_valid: leaves with a bound embedding. [L] bool
        leaf_ids: leaf of every Gaussian. [N]
        leaf_centers: codebook centre of every leaf, for the neighbour expansion. [L, C]
        negative_embeddings: optional unit embeddings of negative texts. [K, D]
        neighbours: expand to close leaves among the top ``top_k``.
        neighbour_distance: the largest mean-abs distance between leaf centres to count as close.

    Returns:
        :class:`QueryResult`; a text that matches nothing well still selects its best leaf, with
        its (low) score.
    """
    if leaf_embeddings.numel() == 0 or not bool(leaf_valid.any()):
        raise QueryError("no leaf has a language embedding yet: train through the last stage (language binding) first")
    emb = leaf_embeddings.float()
    t = F.normalize(text_embedding.float().to(emb.device), dim=-1)
    if t.shape[0] != emb.shape[1]:
        raise QueryError(
            f"text embedding has {t.shape[0]} dimensions but the leaves' language embeddings have {emb.shape[1]}: "
            "use the CLIP model (or text table) that made the mask features"
        )
    scores = emb @ t
    if negative_embeddings is not None and negative_embeddings.numel():
        scores = scores - (emb @ F.normalize(negative_embeddings.float().to(emb.device), dim=-1).T).amax(dim=1)
    scores = torch.where(leaf_valid.to(emb.device), scores, torch.full_like(scores, float("-inf")))
    best = int(torch.argmax(scores))
    selected = torch.tensor([best], device=emb.device)
    if neighbours and leaf_centers is not None:
        k = min(top_k, int(leaf_valid.sum()))
        top = torch.topk(scores, k).indices
        dist = (leaf_centers[top].float() - leaf_centers[best].float()).abs().mean(-1)
        selected = torch.unique(torch.cat([selected, top[dist <= neighbour_distance]]))
    ids = leaf_ids.to(emb.device)
    sel_mask = torch.isin(ids, selected)
    finite = scores[leaf_valid.to(emb.device)]
    lo, hi = float(finite.min()), float(finite.max())
    rel_leaf = ((scores - lo) / max(hi - lo, 1e-6)).clamp(0, 1)
    rel_leaf = torch.where(torch.isfinite(scores), rel_leaf, torch.zeros_like(rel_leaf))
    return QueryResult(text, scores, best, float(scores[best]), selected, sel_mask, rel_leaf[ids])


def label_points(text_embeddings: Tensor, leaf_embeddings: Tensor, leaf_valid: Tensor, leaf_ids: Tensor) -> Tensor:
    """Point-level labelling (ScanNet protocol): each Gaussian gets the text its leaf matches best.

    Args:
        text_embeddings: unit embeddings of the class texts. [T, D]
        leaf_embeddings [L, D], leaf_valid [L], leaf_ids [N].

    Returns:
        scores [N, T] (cosine of each Gaussian's leaf with each text; leaves without language
        score -1 for every text, so their Gaussians take text 0 with score -1).
    """
    emb = leaf_embeddings.float()
    s = emb @ F.normalize(text_embeddings.float().to(emb.device), dim=-1).T  # [L, T]
    s = torch.where(leaf_valid.to(emb.device)[:, None], s, torch.full_like(s, -1.0))
    return s[leaf_ids.to(emb.device)]


def relevancy_colormap(x: Tensor) -> Tensor:
    """A perceptual blue -> yellow colour map of values in [0, 1]. [..., 3]"""
    stops = torch.tensor(
        [[0.267, 0.005, 0.329], [0.230, 0.322, 0.546], [0.128, 0.567, 0.551], [0.369, 0.789, 0.383], [0.993, 0.906, 0.144]],
        device=x.device,
    )
    t = x.clamp(0, 1) * (stops.shape[0] - 1)
    i = t.floor().long().clamp_max(stops.shape[0] - 2)
    f = (t - i)[..., None]
    return stops[i] * (1 - f) + stops[i + 1] * f


@dataclass
class ActiveQuery:
    """The query the viewer shows: per-Gaussian relevancy and selection (``model.query_state``)."""

    result: Optional[QueryResult]
    relevancy: Optional[Tensor]
    selected: Tensor
