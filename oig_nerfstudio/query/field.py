"""The query field (docs/method.md, "Queries"): text -> embedding -> leaves -> Gaussians.

- :class:`TextEncoder` turns texts into unit embeddings, either with the same open_clip model that
  made the mask features (its text tower) or from a precomputed table (a JSON object mapping each
  text to its vector, as LangSplat-style scenes ship), for scenes whose features came from elsewhere;
- :func:`query_leaves` scores every leaf by the cosine similarity of its language embedding with the
  text, selects the best leaf, optionally expands to neighbouring leaves, and gives a per-Gaussian
  relevancy (its leaf's score) and selection mask. :class:`QueryConfig` holds the rule; its
  defaults are the official code's (``render_lerf_by_text.py``): leaves without language (matched
  in fewer than ``min_views`` views) score 0, as the reference's zeroed features do; among the 10
  best leaves, a candidate joins the best one when the L2 distance between their leaf centres in
  the raw (unnormalised) instance-feature space is below 0.9 and its leaf number (root * k2 +
  slot) is below the best one's + k2 (the reference's signed condition, see ``neighbour_id_rule``);
  beyond the reference, ``language_expansion`` also selects every bound leaf whose language is close
  to the best leaf's (the other fragments of its object, :func:`language_neighbours`);
- :func:`label_points` scores every Gaussian against a list of texts (ScanNet protocol);
  :func:`point_labels` turns the scores into labels, -1 for Gaussians whose leaf has no language,
  and :func:`nearest_labelled` gives each of those the label of the nearest labelled Gaussian
  (3D distance between centres) when a label is wanted everywhere.

Negative texts (optional) make a query relative: a leaf's score becomes its similarity to the query
minus its largest similarity to any negative text, so "chair" with negative "table" prefers leaves
that are more chair than table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from oig_nerfstudio.preprocess.clip_features import load_clip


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
            if not bool(torch.isfinite(t).all()):
                raise QueryError(f"{path}: the embedding of {k!r} holds NaN or infinite values (at index "
                                 f"{int((~torch.isfinite(t)).nonzero()[0])}): regenerate the table")
            table[k] = F.normalize(t, dim=0)
        dims = {t.shape[0] for t in table.values()}
        if len(dims) != 1:
            raise QueryError(f"{path}: embeddings of different lengths {sorted(dims)}")
        return cls(table=table)

    @classmethod
    def from_clip(cls, model_name: str, pretrained: Optional[str], device="cpu", random_weights: bool = False,
                  checkpoint: Optional[Path] = None) -> "TextEncoder":
        """The text tower of an open_clip model (the one that made the image features)."""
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


NeighbourIdRule = Literal["reference", "same_root", "none"]


@dataclass
class QueryConfig:
    """How a text query picks its leaves; the defaults are the official code's (render_lerf_by_text.py)."""

    top_k: int = 10
    """Candidates of the neighbour expansion: the best leaves by score, the best one included (reference: 10)."""
    neighbour_distance: float = 0.9
    """A candidate joins the best leaf when their leaf centres are closer than this (reference: L2 below 0.9)."""
    neighbour_metric: Literal["l2", "mean_abs"] = "l2"
    """Distance between leaf centres: Euclidean (reference) or the mean absolute difference (the earlier rule)."""
    neighbour_centers: Literal["raw", "codebook"] = "raw"
    """Leaf centres compared: mean raw (unnormalised) instance feature of each leaf's Gaussians (reference) or the codebook's."""
    neighbour_id_rule: NeighbourIdRule = "reference"
    """Leaf-number condition (number = root * k2 + slot): 'reference' keeps number - best's < k2, 'same_root', or 'none'."""
    unbound_leaves: Literal["zero", "excluded"] = "zero"
    """Leaves without language (fewer than min_views views): score 0 like the reference's zeroed features, or never selected."""
    language_expansion: Optional[float] = None
    """Beyond the reference: also select every bound leaf whose language embedding has cosine >= this with the best leaf's; None: off."""
    mask_consistency: Optional[float] = None
    """Beyond the reference: drop a selected Gaussian whose centre lies in its leaf's matched masks in under this share of the views that see it; None: off."""
    mask_consistency_min_views: int = 2
    """Mask consistency: only Gaussians seen (centre visible, leaf matched) in at least this many views can be dropped."""

    @classmethod
    def earlier(cls) -> "QueryConfig":
        """The rule this package used before following the official code: codebook centres, mean-abs
        distance 0.1, no leaf-number condition, unbound leaves never selected."""
        return cls(neighbour_distance=0.1, neighbour_metric="mean_abs", neighbour_centers="codebook",
                   neighbour_id_rule="none", unbound_leaves="excluded")

    @classmethod
    def whole_objects(cls, min_cosine: float = 0.9, mask_consistency: Optional[float] = 0.3) -> "QueryConfig":
        """The whole-object selection (beyond the reference): the reference rule, plus every bound leaf
        whose language has cosine >= ``min_cosine`` with the best leaf's (its object's other fragments),
        without the Gaussians inside their leaf's matched masks in under ``mask_consistency`` of the views
        that see them (the floor around a small object that shares its leaf; None: keep them)."""
        return cls(language_expansion=min_cosine, mask_consistency=mask_consistency)


def mask_consistent(selected: Tensor, votes: Optional[Tensor], min_share: Optional[float], min_views: int = 2) -> Tensor:
    """``selected`` [N] bool without the Gaussians that are inconsistent with their leaf's masks: seen in at
    least ``min_views`` views (``votes`` [N, 2]: visible, inside; from
    :func:`oig_nerfstudio.model.mask_votes.gaussian_mask_votes`) and inside the matched mask in under
    ``min_share`` of them. Unchanged when ``min_share`` or ``votes`` is None."""
    if min_share is None or votes is None:
        return selected
    if votes.shape[0] != selected.shape[0]:
        raise ValueError(f"mask votes for {votes.shape[0]} Gaussians, selection of {selected.shape[0]}: rebind the language")
    v = votes.to(selected.device)
    seen, inside = v[:, 0].float(), v[:, 1].float()
    return selected & ~((seen >= min_views) & (inside < min_share * seen))


@dataclass
class QueryResult:
    """The answer to one text query.

    scores [L] (cosine per leaf; leaves without language score 0, or -inf when the config excludes
    them), best_leaf, best_score, selected_leaves [k], selected [N] bool (Gaussians of the selected
    leaves), relevancy [N] (each Gaussian's leaf score mapped to [0, 1] over the leaves with
    language; 0 for the others).
    """

    text: str
    scores: Tensor
    best_leaf: int
    best_score: float
    selected_leaves: Tensor
    selected: Tensor
    relevancy: Tensor


def leaf_mean_features(features: Tensor, leaf_ids: Tensor, num_leaves: int) -> Tensor:
    """Mean feature of each leaf's Gaussians (0 for a leaf without Gaussians). [L, C]

    With the raw (unnormalised) instance features this is the reference's leaf centre: its fine
    k-means runs on the raw features, so a centre is the mean raw feature of its members.
    """
    ids = leaf_ids.to(features.device).long()
    sums = torch.zeros(num_leaves, features.shape[1], device=features.device, dtype=torch.float32)
    sums.index_add_(0, ids, features.float())
    counts = torch.bincount(ids, minlength=num_leaves).clamp_min(1).unsqueeze(1)
    return sums / counts


def reference_leaf_numbers(leaf_to_coarse: Tensor, leaf_to_fine: Tensor, slots_per_root: int) -> Tensor:
    """The reference's leaf number of each leaf, root * k2 + slot (its leaves are all k1 * k2 slots). [L]"""
    return leaf_to_coarse.long() * int(slots_per_root) + leaf_to_fine.long()


def query_leaves(
    text_embedding: Tensor,
    leaf_embeddings: Tensor,
    leaf_valid: Tensor,
    leaf_ids: Tensor,
    leaf_centers: Optional[Tensor] = None,
    negative_embeddings: Optional[Tensor] = None,
    neighbours: bool = True,
    config: Optional[QueryConfig] = None,
    leaf_numbers: Optional[Tensor] = None,
    slots_per_root: Optional[int] = None,
    text: str = "",
) -> QueryResult:
    """Select the leaves (and Gaussians) answering one text query.

    The best leaf is the one whose embedding is most similar to the text (cosine). With
    ``neighbours``, each other leaf among the ``config.top_k`` best joins it when
    ``distance(centre, best's centre) < config.neighbour_distance`` and, when ``leaf_numbers`` and
    ``slots_per_root`` are given, the leaf-number condition of ``config.neighbour_id_rule`` holds:
    ``"reference"``: ``number - best's number < slots_per_root`` (signed: every leaf of the best
    one's root and of lower-numbered roots passes, of the next root only slots below the best's,
    of later roots none; the official code's condition, marked TODO there), ``"same_root"``:
    ``number // slots_per_root`` equal, ``"none"``: no condition.
    With ``config.language_expansion`` set, every bound leaf whose language embedding has at least
    that cosine with the best leaf's joins too, whatever ``neighbours`` says (:func:`language_neighbours`).

    Args:
        text_embedding: unit text embedding. [D]
        leaf_embeddings: language embedding per leaf (unit, or 0 when unbound). [L, D]
        leaf_valid: leaves with a bound embedding. [L] bool
        leaf_ids: leaf of every Gaussian. [N]
        leaf_centers: centre of every leaf, for the neighbour expansion (which centres is the
            caller's choice, see ``QueryConfig.neighbour_centers``). [L, C]
        negative_embeddings: optional unit embeddings of negative texts. [K, D]
        neighbours: expand to close leaves among the top ``config.top_k``.
        config: the selection rule (default ``QueryConfig()``, the reference's).
        leaf_numbers: each leaf's number in the reference's layout, root * k2 + slot
            (:func:`reference_leaf_numbers`). [L]
        slots_per_root: k2 of that layout.

    Returns:
        :class:`QueryResult`; a text that matches nothing well still selects its best leaf, with
        its (low) score.
    """
    cfg = config if config is not None else QueryConfig()
    if cfg.unbound_leaves not in ("zero", "excluded"):
        raise QueryError(f"unbound_leaves must be 'zero' or 'excluded', got {cfg.unbound_leaves!r}")
    if leaf_embeddings.numel() == 0 or not bool(leaf_valid.any()):
        raise QueryError("no leaf has a language embedding yet: train through the last stage (language binding) first")
    emb = leaf_embeddings.float()
    t = F.normalize(text_embedding.float().to(emb.device), dim=-1)
    if t.shape[0] != emb.shape[1]:
        raise QueryError(
            f"text embedding has {t.shape[0]} dimensions but the leaves' language embeddings have {emb.shape[1]}: "
            "use the CLIP model (or text table) that made the mask features"
        )
    valid = leaf_valid.to(emb.device)
    scores = emb @ t
    if negative_embeddings is not None and negative_embeddings.numel():
        scores = scores - (emb @ F.normalize(negative_embeddings.float().to(emb.device), dim=-1).T).amax(dim=1)
    fill = 0.0 if cfg.unbound_leaves == "zero" else float("-inf")
    scores = torch.where(valid, scores, torch.full_like(scores, fill))
    best = int(torch.argmax(scores))
    selected = torch.tensor([best], device=emb.device)
    if neighbours and leaf_centers is not None:
        selected = torch.unique(torch.cat([selected, _neighbours(scores, valid, best, leaf_centers, cfg,
                                                                 leaf_numbers, slots_per_root)]))
    if cfg.language_expansion is not None:
        selected = torch.unique(torch.cat([selected, language_neighbours(emb, valid, best, cfg.language_expansion)]))
    ids = leaf_ids.to(emb.device)
    sel_mask = torch.isin(ids, selected)
    bound = scores[valid]
    lo, hi = float(bound.min()), float(bound.max())
    rel_leaf = ((scores - lo) / max(hi - lo, 1e-6)).clamp(0, 1)
    rel_leaf = torch.where(valid, rel_leaf, torch.zeros_like(rel_leaf))
    return QueryResult(text, scores, best, float(scores[best]), selected, sel_mask, rel_leaf[ids])


def _neighbours(scores: Tensor, valid: Tensor, best: int, centers: Tensor, cfg: QueryConfig,
                numbers: Optional[Tensor], slots_per_root: Optional[int]) -> Tensor:
    """Leaves among the top ``cfg.top_k`` (the best excluded) that join the best one (see query_leaves)."""
    pool = scores.shape[0] if cfg.unbound_leaves == "zero" else int(valid.sum())
    top = torch.topk(scores, min(int(cfg.top_k), pool)).indices
    cand = top[top != best]
    diff = centers[cand].float() - centers[best].float()
    if cfg.neighbour_metric == "l2":
        dist = diff.norm(dim=-1)
    elif cfg.neighbour_metric == "mean_abs":
        dist = diff.abs().mean(-1)
    else:
        raise QueryError(f"neighbour_metric must be 'l2' or 'mean_abs', got {cfg.neighbour_metric!r}")
    ok = dist < float(cfg.neighbour_distance)
    if numbers is not None and slots_per_root is not None and cfg.neighbour_id_rule != "none":
        num = numbers.to(scores.device).long()
        k2 = int(slots_per_root)
        if cfg.neighbour_id_rule == "reference":
            ok &= (num[cand] - num[best]) < k2
        elif cfg.neighbour_id_rule == "same_root":
            ok &= (num[cand] // k2) == (num[best] // k2)
        else:
            raise QueryError(f"neighbour_id_rule must be 'reference', 'same_root' or 'none', got {cfg.neighbour_id_rule!r}")
    return cand[ok]


def language_neighbours(leaf_embeddings: Tensor, leaf_valid: Tensor, best: int, min_cosine: float) -> Tensor:
    """Bound leaves whose language embedding has cosine >= ``min_cosine`` with leaf ``best``'s (beyond the
    reference): the other fragments of the best leaf's object, which inherited its language. [k]

    Args:
        leaf_embeddings: unit language embedding per leaf (0 when unbound). [L, D]
        leaf_valid: leaves with a bound embedding. [L] bool
        best: the query's best leaf (an unbound best leaf has no language neighbours).
        min_cosine: in [-1, 1].
    """
    if not -1.0 <= float(min_cosine) <= 1.0:
        raise QueryError(f"language_expansion must be a cosine in [-1, 1], got {min_cosine}")
    valid = leaf_valid.to(leaf_embeddings.device)
    if not bool(valid[best]):
        return torch.zeros(0, dtype=torch.long, device=leaf_embeddings.device)
    emb = F.normalize(leaf_embeddings.float(), dim=-1)
    cos = emb @ emb[best]
    return torch.nonzero(valid & (cos >= float(min_cosine))).squeeze(1)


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


def point_labels(scores: Tensor, bound: Tensor) -> tuple:
    """Labels from :func:`label_points`' scores: each Gaussian's best text, or -1 (with score -1) where its
    leaf has no language (``bound`` [N] False), which would otherwise fall on text 0 with score -1.

    Returns:
        labels [N] int64 (-1: none), label scores [N].
    """
    best, labels = scores.max(dim=1)
    ok = bound.to(scores.device)
    labels = torch.where(ok, labels, torch.full_like(labels, -1))
    best = torch.where(ok, best, torch.full_like(best, -1.0))
    return labels, best


def nearest_labelled(means: Tensor, labelled: Tensor) -> Tensor:
    """Index of the nearest labelled Gaussian (Euclidean distance between centres) of every Gaussian; a labelled
    one is its own nearest. A k-d tree (scipy); :func:`nearest_labelled_reference` is the brute-force reference.

    Args:
        means: centres [N, 3].
        labelled: [N] bool, at least one True.

    Returns:
        [N] int64 indices into ``means``.
    """
    from scipy.spatial import cKDTree

    if not bool(labelled.any()):
        raise QueryError("no Gaussian has a label, so none can lend its label to the others")
    pts = means.detach().cpu().double().numpy()
    keep = torch.nonzero(labelled.cpu()).squeeze(1)
    _, j = cKDTree(pts[keep.numpy()]).query(pts, k=1)
    out = keep[torch.from_numpy(j).long()]
    out[keep] = keep  # itself, also where another labelled Gaussian has the very same centre
    return out.to(means.device)


def nearest_labelled_reference(means: Tensor, labelled: Tensor, chunk: int = 4096) -> Tensor:
    """:func:`nearest_labelled` by brute force (every distance, in chunks): slow and obviously right. [N]"""
    keep = torch.nonzero(labelled).squeeze(1)
    cand = means[keep].double()
    out = []
    for start in range(0, means.shape[0], chunk):
        d = torch.cdist(means[start:start + chunk].double(), cand)
        out.append(keep[d.argmin(dim=1)])
    out = torch.cat(out) if out else torch.zeros(0, dtype=torch.long, device=means.device)
    out[keep] = keep
    return out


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
