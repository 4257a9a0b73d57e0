"""The coarse and fine codebook stages (docs/method.md, "Codebook"; docs/fidelity.md rows 6.x).

:class:`CodebookStages` is the part of :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModel`
that does the two codebook stages' work:

- at each stage's start, the pseudo ground truth of every training view (:meth:`CodebookStages.build_pseudo_gt`)
  and, for the fine stage, the leaf slots per root (the adaptive k2) and the first leaves;
- the reassignments on the reference's schedule: the coarse k-means every ``coarse_update_every`` steps, the
  current root's leaves every ``fine_update_every`` steps, one root after the other (``fine_root_every``);
- the instance features' learning-rate drop in the coarse stage;
- what the codebook clusters (:meth:`CodebookStages.codebook_features`, :meth:`CodebookStages.source_positions`)
  and the straight-through quantised features (:meth:`CodebookStages.quantized_instance_features`);
- the training render (:meth:`CodebookStages._codebook_stage_render`: the quantised features, the scale
  augmentation, in the fine stage the current root alone) and L_p against the pseudo ground truth
  (:meth:`CodebookStages._codebook_loss`).

The k-means and the codebook itself are :mod:`~oig_nerfstudio.model.codebook` and
:mod:`~oig_nerfstudio.model.kmeans`; the pipeline calls :meth:`CodebookStages.stage_cb` before every step.
The methods use the model's config, schedule, features and renderer (the model class mixes this in).
"""

from __future__ import annotations

import logging
from typing import Callable, Dict, List, Optional, Tuple, Union

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.model import adaptive_k2
from oig_nerfstudio.model.association import _progress
from oig_nerfstudio.model.codebook import (
    TwoLevelCodebook,
    fit_coarse,
    fit_fine,
    fit_fine_root,
    init_fine_random,
    masked_pixel_loss,
    pseudo_gt_feature_map,
    pseudo_gt_from_table,
    pseudo_gt_l1_loss,
    pseudo_gt_table,
    quantize,
    to_source_frame,
)
from oig_nerfstudio.model.schedule import Stage

LOG = logging.getLogger(__name__)

ViewsFn = Callable[[], Tuple[Cameras, List[Tensor]]]
"""Returns the training cameras and their mask maps [H, W] (-1 none) at the training resolution."""
FineKFn = Callable[[], Union[int, Tensor]]
"""Returns k2 per root by the earlier rule (``adaptive_k2_rule = "centres"``)."""


class CodebookStages:
    """The codebook stages' per-step work, mixed into the OpenInsGaussian model."""

    def stage_cb(self, step: int, fine_k: Optional[FineKFn] = None,
                 views: Optional[ViewsFn] = None) -> None:
        """Starts each stage's one-shot work and reassigns the codebook on the reference's schedule
        (docs/method.md, "Codebook"; docs/fidelity.md rows 6.x).

        At the first step of the coarse and of the fine stage (or the first step run in them, resuming
        without it): the pseudo ground truth of every training view (:meth:`build_pseudo_gt`); at the fine
        stage's start also the leaf slots per root and the first leaves (:meth:`start_fine_codebook`).
        Then the coarse k-means every ``coarse_update_every`` steps, the current root's leaves every
        ``fine_update_every`` steps (:meth:`_needs_fit`, :meth:`fine_root_at`).

        Args:
            step: the training step about to run.
            fine_k: returns k2 per root by the earlier rule (``adaptive_k2_rule = "centres"``).
            views: returns the training cameras and their mask maps [H, W] (-1 none) at the training
                resolution, for the pseudo ground truth and the reference's adaptive k2.
        """
        cfg = self.config
        if cfg.mode == "lift":  # the lifting path has no codebook stages (oig_nerfstudio.model.lifting)
            return
        stage = self.stage_at(step)
        if stage in ("coarse", "fine", "done") and self.pgt_features is None:
            # the stage-1 instance features, frozen (pseudo_gt_source "frozen", association_mask_feature "pseudo_gt")
            self.pgt_features = self.rendered_instance_features().detach().clone()
        if stage in ("coarse", "fine") and cfg.pseudo_gt_source == "render" and self.pseudo_gt_stage != stage:
            self.build_pseudo_gt(views, stage)
        if stage == "coarse":
            if self._needs_fit("coarse", step):
                self.fit_coarse_codebook(step)
        elif stage in ("fine", "done"):
            if self.codebook is None:
                self.fit_coarse_codebook(step)
            if stage == "fine":
                if not self.codebook.has_fine:
                    self.start_fine_codebook(step, fine_k, views)
                if self._needs_fit("fine", step):
                    self.fit_fine_codebook(step, root=self.fine_root_at(step))
            elif not self.codebook.has_fine:  # training ended before the fine stage: every root at once
                self.fit_fine_codebook(step, fine_k() if fine_k is not None else None)

    def update_interval(self, level: str) -> int:
        """Steps between two reassignments of a codebook level (``coarse`` or ``fine``)."""
        cfg = self.config
        if cfg.codebook_update_every is not None:
            return max(1, int(cfg.codebook_update_every))
        return max(1, int(cfg.coarse_update_every if level == "coarse" else cfg.fine_update_every))

    def _needs_fit(self, level: str, step: int) -> bool:
        """Whether ``level`` is reassigned before ``step``. The reference reassigns at iteration i when
        ``i % freq == 1`` or i is the coarse stage's first; its iteration i is our step i - 1 and its stages
        start at multiples of ``freq``, so here: ``(step - stage start) % freq == 0``, counted from the stage's
        first step so that shortened schedules keep the rule."""
        start = self.schedule.start_of("coarse" if level == "coarse" else "fine")
        have = self.codebook is not None and (level == "coarse" or self.codebook.has_fine)
        if not have:
            return True
        if self._last_fit_step.get(level) == step:
            return False
        return (step - start) % self.update_interval(level) == 0

    def fine_root_at(self, step: int) -> Optional[int]:
        """The root the fine stage works on at ``step`` (None: all roots, ``fine_root_every <= 0``).

        The reference starts at root 0 and moves to the next at iteration i when
        ``(i - fine start) % fine_root_every == 0``, wrapping after k1 - 1; with iteration = step + 1 that is
        ``((step + 1 - fine start) // fine_root_every) % k1``. The move comes one step before that root's first
        reassignment (as in the reference)."""
        every = int(self.config.fine_root_every)
        if every <= 0:
            return None
        k1 = self.codebook.num_roots if self.codebook is not None else int(self.config.coarse_clusters)
        since = max(0, step + 1 - self.schedule.start_of("fine"))
        return (since // every) % max(1, k1)

    def ins_feat_lr_scale(self, step: int) -> float:
        """The instance features' learning-rate factor at ``step``: ``coarse_ins_feat_lr_scale`` in the coarse
        stage (the reference's 0.0001 for iterations start_root < i <= start_leaf), else 1."""
        return float(self.config.coarse_ins_feat_lr_scale) if self.stage_at(step) == "coarse" else 1.0

    def _set_ins_feat_lr(self, optimizers: Optimizers, step: int) -> None:
        """Apply :meth:`ins_feat_lr_scale` to the ``ins_feat`` optimiser, relative to its configured rate (kept in
        its param group as ``oig_base_lr``, so checkpoints carry it). An ``ins_feat`` scheduler owns the rate: then
        nothing is changed."""
        opt = optimizers.optimizers.get("ins_feat")
        if opt is None or "ins_feat" in getattr(optimizers, "schedulers", {}):
            return
        scale = self.ins_feat_lr_scale(step)
        for group in opt.param_groups:
            base = group.setdefault("oig_base_lr", group["lr"])
            group["lr"] = base * scale

    @torch.no_grad()
    def build_pseudo_gt(self, views: Optional[ViewsFn], stage: str) -> None:
        """Every training view's pseudo-GT table (the reference's ``construct_pseudo_ins_feat``): each SAM mask's
        mean feature in a render of the continuous features ``(normalize(f) + 1) / 2`` of all Gaussians at the
        training resolution; masks varying more than ``pseudo_gt_variance`` set to 0 (:func:`pseudo_gt_table`)."""
        got = views() if views is not None else None
        if not got or not got[1]:
            raise RuntimeError(
                "the codebook stages need each training view's masks for their pseudo ground truth: train with the "
                "openinsgaussian pipeline and datamanager (SAM masks), or pass --pipeline.model.pseudo-gt-source frozen"
            )
        cameras, maps = got
        feat = self.rendered_instance_features().detach()
        tables, keeps = [], []
        with _progress(f"Pseudo ground truth ({stage} stage)", len(maps)) as advance:
            for v, mask_map in enumerate(maps):
                camera = cameras[v : v + 1].to(self.device)
                camera.metadata = {"cam_idx": v}
                channels = {"f": feat}
                out = self.render_frozen(camera, channels) if self._uses_frozen_geometry(camera) else self.render(
                    camera, channels, rgb=False)
                m = mask_map.to(self.device).long()
                if out["f"].shape[:2] != m.shape:
                    raise ValueError(f"training view {v}: render {tuple(out['f'].shape[:2])} but mask map "
                                     f"{tuple(m.shape)}: the mask maps must be at the training resolution")
                num_masks = int(m.max()) + 1 if m.numel() else 0
                table, keep = pseudo_gt_table(out["f"], m, max(0, num_masks), self.config.pseudo_gt_variance)
                tables.append(table)
                keeps.append(keep)
                advance()
        self.pseudo_gt_tables, self.pseudo_gt_keep, self.pseudo_gt_stage = tables, keeps, stage
        # each table was made from its view's own mask map, so it fits that map: training need not check it again
        self._pseudo_gt_checked = dict(enumerate(tables))
        kept, total = sum(int(k.sum()) for k in keeps), sum(int(k.numel()) for k in keeps)
        CONSOLE.log(f"Pseudo ground truth for the {stage} stage: {len(maps)} views, {kept} of {total} masks kept "
                    f"(feature variance <= {self.config.pseudo_gt_variance} or large)")

    @torch.no_grad()
    def fine_slots_per_root(self, fine_k: Optional[FineKFn] = None,
                            views: Optional[ViewsFn] = None) -> Union[int, Tensor]:
        """Leaf slots per root for the fine stage (docs/fidelity.md 6.6): k2 without the adaptive k2; the
        reference's rule (:func:`~oig_nerfstudio.model.adaptive_k2.root_mask_counts_fast`, equal to the per-root
        loop :func:`~oig_nerfstudio.model.adaptive_k2.root_mask_counts`; it also sets :attr:`root_occurs`), or
        the earlier rule through ``fine_k``."""
        cfg = self.config
        k2 = int(cfg.fine_clusters)
        self.root_occurs = None
        if not cfg.adaptive_fine_clusters:
            return k2
        if cfg.adaptive_k2_rule == "centres":
            return fine_k() if fine_k is not None else k2
        if cfg.adaptive_k2_rule != "reference":
            raise ValueError(f"adaptive_k2_rule must be 'reference' or 'centres', got {cfg.adaptive_k2_rule!r}")
        if self.pseudo_gt_stage != "fine":
            self.build_pseudo_gt(views, "fine")
        cameras, maps = views()
        with _progress("Adaptive k2: roots rendered per view", len(maps)) as advance:
            counts, occurs = adaptive_k2.root_mask_counts_fast(self, cameras, maps, self.pseudo_gt_tables,
                                                               self.pseudo_gt_keep, self.source_scale(), advance)
        self.root_occurs = occurs.to(self.device)
        slots = adaptive_k2.reference_k2_per_root(counts, k2)
        CONSOLE.log(f"Adaptive k2: {int(slots.sum())} leaf slots over {slots.numel()} roots "
                    f"(min(masks + 1, {k2}) per root); roots absent from a view: {int((~occurs).sum())} of "
                    f"{occurs.numel()} (root, view) pairs")
        return slots

    @torch.no_grad()
    def start_fine_codebook(self, step: int, fine_k: Optional[FineKFn] = None,
                            views: Optional[ViewsFn] = None) -> None:
        """The fine stage's start: leaf slots per root, then, for the one-root-at-a-time schedule, every slot
        set to a random Gaussian's feature and every Gaussian on the nearest slot of its root
        (:func:`init_fine_random`; each root is refitted when its turn comes), else every root fitted at once."""
        cfg = self.config
        assert self.codebook is not None
        slots = self.fine_slots_per_root(fine_k, views)
        if self.fine_root_at(step) is None:
            self.fit_fine_codebook(step, slots)
            return
        book = self.codebook
        res = init_fine_random(self.codebook_features(), book.coarse_ids.to(self.device), slots, cfg.fine_clusters,
                               book.num_roots, seed=cfg.codebook_seed + 1)
        self.codebook = book.with_fine(res)
        self.leaf_embeddings = None
        self.gaussian_mask_votes = None
        fine_steps = self.schedule.fine_end - self.schedule.start_of("fine")
        visited = min(book.num_roots, (fine_steps + 1) // max(1, cfg.fine_root_every) + 1)
        if visited < book.num_roots:
            CONSOLE.log(f"[yellow]The fine stage ({fine_steps} steps, a root every {cfg.fine_root_every}) reaches "
                        f"{visited} of {book.num_roots} roots: the others keep their initial leaves. Pass "
                        f"--pipeline.model.fine-root-every {max(1, fine_steps // book.num_roots)} to reach every root")

    @torch.no_grad()
    def fit_coarse_codebook(self, step: int) -> None:
        """k-means over [feature, position_weight * xyz] (k1 roots), the features in ``codebook_feature_space``
        and the centres in ``codebook_position_units``; warm-started from the previous roots when reassigning."""
        cfg = self.config
        g = self.codebook_features()
        init = None
        book = self.codebook
        if (book is not None and book.coarse_centers.shape[0] == cfg.coarse_clusters
                and book.feature_space == cfg.codebook_feature_space):
            init = book.coarse_centers.to(g)
        res = fit_coarse(
            g,
            self.source_positions(),
            k1=cfg.coarse_clusters,
            pos_weight=cfg.position_weight,
            iters=cfg.kmeans_iters,
            seed=cfg.codebook_seed,
            init=cfg.kmeans_init,
            init_centers=init,
            empty=cfg.kmeans_empty_cluster,
        )
        self.codebook = TwoLevelCodebook.from_coarse(res, cfg.instance_feature_dim, cfg.position_weight,
                                                     feature_space=cfg.codebook_feature_space)
        self._last_fit_step["coarse"] = step
        LOG.debug("step %d: coarse k-means reassigned (%d roots)", step, self.codebook.num_roots)
        self.leaf_embeddings = None
        self.gaussian_mask_votes = None

    @torch.no_grad()
    def fit_fine_codebook(self, step: int, k_per_root: Optional[Union[int, Tensor]] = None,
                          root: Optional[int] = None) -> None:
        """The fine level: one root's leaves reassigned (``root``, the reference's schedule:
        :func:`fit_fine_root`), or every root at once with ``k_per_root`` leaves (an int or [num_roots];
        default: the current slots per root, or k2 for every root before the fine level exists)."""
        cfg = self.config
        assert self.codebook is not None
        g = self.codebook_features()
        if root is not None and self.codebook.has_fine:
            self.codebook = fit_fine_root(self.codebook, g, root, iters=cfg.kmeans_iters,
                                          empty=cfg.kmeans_empty_cluster)
        else:
            if k_per_root is None:  # keep the slots the fine stage started with (the adaptive k2), else k2
                book = self.codebook
                k_per_root = book.fine_valid.sum(1).clamp_min(1).long() if book.has_fine else cfg.fine_clusters
            init = None
            if self.codebook.has_fine and self.codebook.fine_centers.shape[1] == cfg.fine_clusters:
                init = self.codebook.fine_centers.to(g)
            res = fit_fine(
                g,
                self.codebook.coarse_ids,
                k2_per_root=k_per_root,
                k2=cfg.fine_clusters,
                num_roots=self.codebook.num_roots,
                iters=cfg.kmeans_iters,
                seed=cfg.codebook_seed,
                init=cfg.kmeans_init,
                init_centers=init,
                empty=cfg.kmeans_empty_cluster,
            )
            self.codebook = self.codebook.with_fine(res)
        self._last_fit_step["fine"] = step
        LOG.debug("step %d: fine k-means reassigned (%d leaves)", step, self.codebook.num_leaves)
        self.leaf_embeddings = None
        self.gaussian_mask_votes = None

    # ------------------------------------------------------------------------------------------
    # the codebook's features and positions, the stages' training render and L_p
    # ------------------------------------------------------------------------------------------
    def quantized_instance_features(self, feat: Optional[Tensor] = None) -> Tensor:
        """Rendered instance features of every Gaussian's codebook centre, straight-through (gradients reach
        ``ins_feat``): its leaf's once the fine level exists, else its root's. For a raw-space codebook (the
        reference's ``_ins_feat_q = f - f.detach() + c``) the centre is normalised for the render. [N, C]"""
        f = self.ins_feat if feat is None else feat
        book = self.codebook
        if book is None:
            return self.rendered_instance_features(f)
        centers = book.leaf_features() if book.has_fine else book.coarse_features()
        if book.feature_space == "raw":
            return self.rendered_instance_features(quantize(f, centers.to(f)))
        g = self.rendered_instance_features(f)
        return quantize(g, centers.to(g))

    def codebook_features(self) -> Tensor:
        """The per-Gaussian features the codebook clusters (``codebook_feature_space``), detached. [N, C]"""
        if self.config.codebook_feature_space == "raw":
            return self.ins_feat.detach()
        return self.rendered_instance_features().detach()

    def source_positions(self) -> Tensor:
        """Gaussian centres for the coarse k-means: in the data's own units (the dataparser's transform and
        scale undone) for ``codebook_position_units = "source"``, else as trained. [N, 3]"""
        means = self.means.detach()
        if self.config.codebook_position_units == "scene":
            return means
        meta = self.kwargs.get("metadata") or {}
        return to_source_frame(means, meta.get("dataparser_transform"), float(meta.get("dataparser_scale", 1.0)))

    def source_scale(self) -> float:
        """The dataparser's scale (1 without one): scene units per source unit."""
        meta = self.kwargs.get("metadata") or {}
        return float(meta.get("dataparser_scale", 1.0))

    def scene_near_plane(self) -> float:
        """The near plane of every projection (renders, association, adaptive k2) in scene units: ``near_plane``
        (source units, the reference rasterizer's 0.2) x the dataparser scale."""
        return float(self.config.near_plane) * self.source_scale()

    def _codebook_stage_render(self, camera: Cameras, stage: Stage) -> Dict[str, Tensor]:
        """The coarse and fine stages' training render (docs/fidelity.md 6.3, 6.4): the quantised features, the
        scales augmented (:meth:`scale_augmentation_factor`), and in the fine stage only the current root's
        Gaussians (none where the adaptive k2 found the root absent from the view: an empty render)."""
        cfg = self.config
        channels = {"instance_feature": self.quantized_instance_features()}
        if cfg.pseudo_gt_source == "frozen" and self.pgt_features is not None:
            channels["pseudo_gt_feature"] = self.pgt_features.to(self.device)
        factor = self.scale_augmentation_factor()
        subset = None
        root = self.fine_root_at(self.step) if stage == "fine" and cfg.fine_loss == "root_l2" else None
        if root is not None and self.codebook is not None:
            subset = self.root_members(root)
            view = (camera.metadata or {}).get("cam_idx")
            absent = view is not None and not self.root_occurs_in(int(view), root)
            if absent or subset.numel() == 0:
                return self._empty_render(camera, channels)
        if factor == 1.0 and self._uses_frozen_geometry(camera):
            return self.render_frozen(camera, channels, None if subset is None else self.root_weights(root))
        return self.render(camera, channels, rgb=False, subset=subset, scale_factor=factor)

    def root_members(self, root: int) -> Tensor:
        """The Gaussians of one root, ascending indices on the model's device; found once per root and coarse
        assignment (the fine stage renders the current root at every step: a boolean selection would wait for the
        GPU)."""
        ids = self.codebook.coarse_ids  # kept by the fine stage's refits (only a coarse refit replaces it)
        cache = getattr(self, "_root_members_cache", None)
        if cache is None or cache[0] is not ids:
            cache = self._root_members_cache = (ids, {})
        members = cache[1].get(root)
        if members is None:
            members = cache[1][root] = (ids.to(self.device) == root).nonzero().squeeze(1)
        return members

    def root_weights(self, root: int) -> Tensor:
        """1 for the Gaussians of one root and 0 for the others [N] (opacity factors that render the root alone over
        the cached views), kept beside :meth:`root_members` for the root the fine stage works on."""
        members = self.root_members(root)
        kept = getattr(self, "_root_weights_cache", None)
        if kept is None or kept[0] is not members:
            weights = torch.zeros(self.num_points, device=self.device).index_fill_(0, members, 1.0)
            kept = self._root_weights_cache = (members, weights)
        return kept[1]

    def root_occurs_in(self, view: int, root: int) -> bool:
        """Whether the adaptive k2 found ``root`` present in training view ``view`` (True where it did not run),
        read from a host copy of ``root_occurs``."""
        occurs = self.root_occurs
        if occurs is None:
            return True
        host = getattr(self, "_root_occurs_host", None)
        if host is None or host[0] is not occurs:
            host = self._root_occurs_host = (occurs, occurs.detach().cpu())
        return bool(host[1][view, root])

    def _empty_render(self, camera: Cameras, channels: Dict[str, Tensor]) -> Dict[str, Union[Tensor, bool]]:
        """What a render of no Gaussian gives: zero alpha and channels at the camera's size, and
        ``rendered_nothing`` (True) for the loss, which then needs no look at the alpha."""
        _, _, W, H = self._view(camera)
        self.last_size = (H, W)
        out = {"accumulation": torch.zeros(H, W, 1, device=self.device), "rendered_nothing": True}
        for name, values in channels.items():
            out[name] = torch.zeros(H, W, values.shape[-1], device=self.device)
        return out

    def scale_augmentation_factor(self) -> float:
        """The codebook stages' scale augmentation (the reference renderer's ``rescale``): with probability
        ``scale_augmentation`` a factor drawn from U(0, 1) for every scale of this render, else 1."""
        p = float(self.config.scale_augmentation)
        if p <= 0.0 or float(torch.rand(())) >= p:
            return 1.0
        return float(torch.rand(()))

    def _codebook_loss(self, stage: Stage, feat: Tensor, mask: Tensor, outputs: Dict, batch: Dict,
                       zero: Tensor) -> Dict[str, Tensor]:
        """L_p of the coarse and fine stages (docs/fidelity.md 6.3, 6.4): the render of the quantised features
        against the pseudo ground truth over the pixels of rendered alpha > 0.7, channel-summed L1 (coarse) or,
        for the current root rendered alone, L2 (fine); a view where that root never reaches alpha 0.8 gives
        no gradient at all (no optimiser step, as the reference skips the backward). A view without the root
        (:meth:`_empty_render`) is skipped without reading its alpha back from the device."""
        cfg = self.config
        alpha = outputs["accumulation"][..., 0].detach()
        if stage == "fine" and cfg.fine_loss == "root_l2" and self.fine_root_at(self.step) is not None:
            if outputs.get("rendered_nothing") or not float(alpha.max()) > cfg.fine_root_min_alpha:
                return {"pseudo_gt_loss": torch.zeros((), device=feat.device, requires_grad=True)}
            pseudo = self._pseudo_gt_map(outputs, batch, mask)
            lp = masked_pixel_loss(feat, pseudo, alpha > cfg.pseudo_gt_alpha_threshold, "l2")
        elif cfg.pseudo_gt_pixels == "alpha":
            pseudo = self._pseudo_gt_map(outputs, batch, mask)
            lp = masked_pixel_loss(feat, pseudo, alpha > cfg.pseudo_gt_alpha_threshold, "l1")
        elif cfg.pseudo_gt_pixels == "masks":
            lp = pseudo_gt_l1_loss(feat, self._pseudo_gt_map(outputs, batch, mask), mask >= 0)
        else:
            raise ValueError(f"pseudo_gt_pixels must be 'alpha' or 'masks', got {cfg.pseudo_gt_pixels!r}")
        return {"pseudo_gt_loss": cfg.pseudo_gt_loss_weight * lp + zero}

    def _pseudo_gt_map(self, outputs: Dict, batch: Dict, mask: Tensor) -> Tensor:
        """The pseudo ground truth of the batch's view [H, W, C]: its table's rows filled into its masks
        (``pseudo_gt_source = "render"``), or the per-mask means of the frozen stage-1 features' render."""
        if self.config.pseudo_gt_source == "frozen":
            pgt = outputs.get("pseudo_gt_feature")
            if pgt is None:
                raise RuntimeError("codebook stage without pseudo-ground-truth features: the coarse stage did not start")
            return pseudo_gt_feature_map(pgt.detach(), mask)[0]
        if self.pseudo_gt_tables is None:
            raise RuntimeError(
                "codebook stage without a pseudo ground truth: it is built at the stage's start by stage_cb, which the "
                "openinsgaussian pipeline's codebook callback calls with the training views"
            )
        view = batch.get("image_idx")
        if view is None:
            raise KeyError("the batch has no 'image_idx': the pseudo ground truth is per training view")
        # a view's table and mask map stay the same for the whole stage: check that they fit once per table
        table = self.pseudo_gt_tables[int(view)]
        checked = getattr(self, "_pseudo_gt_checked", None)
        if checked is None:
            checked = self._pseudo_gt_checked = {}
        first = checked.get(int(view)) is not table
        pseudo = pseudo_gt_from_table(table.to(mask.device), mask, check=first)[0]
        checked[int(view)] = table
        return pseudo
