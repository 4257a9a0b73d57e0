"""Tests of the language binding (model/language.py) on the trained tiny SYNTHETIC scene."""

import pytest
import torch

from oig_nerfstudio.model import association as A
from oig_nerfstudio.model import language as L


def _keep_language(model):
    """The model's language state, to put back after a test rebinds it (the pipeline is session-wide)."""
    names = ("leaf_embeddings", "leaf_num_views", "leaf_valid", "language_info", "gaussian_mask_votes")
    return {n: getattr(model, n) for n in names}


def test_binding_nothing_warns_and_leaves_no_language(trained_pipeline, monkeypatch):
    """No leaf-mask match at all (under-trained instance features): a warning that says what to change,
    and a graceful result (no leaf valid, finite embeddings); too few views per leaf: the other warning."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    empty = torch.zeros(0, dtype=torch.long)
    try:
        monkeypatch.setattr(L, "associate_leaves", lambda *a, **k: A.AssociationResult(
            empty, empty, empty, torch.zeros(0), seconds=0.0))
        with pytest.warns(RuntimeWarning, match="no leaf matched any mask.*ins-feat.optimizer.lr"):
            info = L.bind_language(model, dm)
        assert info["num_matches"] == 0 and info["num_bound_leaves"] == 0
        assert not bool(model.leaf_valid.any()) and bool(torch.isfinite(model.leaf_embeddings).all())
        monkeypatch.undo()
        monkeypatch.setattr(model.config, "min_views", 10**6)
        with pytest.warns(RuntimeWarning, match="no leaf was matched in >= min_views=1000000"):
            info = L.bind_language(model, dm)
        assert info["num_matches"] > 0 and info["num_bound_leaves"] == 0
    finally:
        for n, v in kept.items():
            setattr(model, n, v)


def test_binding_refuses_nan_embeddings(trained_pipeline, monkeypatch):
    """A NaN in the matched masks' embeddings (a corrupt feature file) is refused, naming the cause,
    and the model's language is left as it was."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    real = dm.mask_embeddings

    def poisoned(views, masks):
        out = real(views, masks).clone()
        out[0, 0] = float("nan")
        return out

    monkeypatch.setattr(dm, "mask_embeddings", poisoned)
    try:
        with pytest.raises(L.LanguageBindingError, match="NaN"):
            L.bind_language(model, dm)
        assert model.leaf_embeddings is kept["leaf_embeddings"]
    finally:
        for n, v in kept.items():
            setattr(model, n, v)


def test_binding_reuses_a_given_association(trained_pipeline):
    """Rebinding with a precomputed association (oig-ablate) gives the same leaves as binding afresh."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    try:
        assoc = L.associate_leaves(model, dm, fast=True)
        L.bind_language(model, dm, aggregation="mean", association=assoc)
        reused = model.leaf_embeddings.clone()
        L.bind_language(model, dm, aggregation="mean")
        torch.testing.assert_close(model.leaf_embeddings, reused)
        assert model.language_info["aggregation"] == "mean"
    finally:
        for n, v in kept.items():
            setattr(model, n, v)


def test_binding_records_the_mask_votes_unless_told_not_to(trained_pipeline):
    """The binding stores every Gaussian's mask votes (visible, inside; inside <= visible, some of each) for the
    mask-consistent selection, records that it did, and stores none with ``mask_votes=False``."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    try:
        info = L.bind_language(model, dm, mask_votes=True)
        votes = model.gaussian_mask_votes
        assert info["mask_votes"] is True
        assert votes.shape == (model.num_points, 2) and votes.dtype == torch.int32
        assert bool((votes[:, 1] <= votes[:, 0]).all()) and bool((votes >= 0).all())
        assert int(votes[:, 1].sum()) > 0 and int((votes[:, 0] > votes[:, 1]).sum()) > 0
        info = L.bind_language(model, dm, mask_votes=False)
        assert info["mask_votes"] is False and model.gaussian_mask_votes is None
    finally:
        for n, v in kept.items():
            setattr(model, n, v)


def test_binding_with_the_core_rescue_records_it_and_only_adds_matches(trained_pipeline):
    """With ``association_rescue`` the binding tries every below-threshold leaf and records how many it tried and
    rescued; it only adds matches, so every leaf bound without it stays bound; without it nothing is recorded."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    try:
        L.bind_language(model, dm)
        plain = model.leaf_valid.clone()
        assert model.language_info["association_rescue"] is None
        model.config.association_rescue = True
        info = L.bind_language(model, dm)
        got = info["association_rescue"]
        assert set(got) == {"leaves_tried", "leaves_rescued"} and 0 <= got["leaves_rescued"] <= got["leaves_tried"]
        assert bool((model.leaf_valid | ~plain).all())
        assert model.language_info["binding"]["association_rescue"] is True
        assert L.non_reference_binding(model) == {"association_rescue": True}
    finally:
        model.config.association_rescue = False
        for n, v in kept.items():
            setattr(model, n, v)


def test_binding_settings_and_where_they_differ_from_the_reference():
    """The settings a binding used: as recorded, or, for a binding recorded before they were, the config's with the
    recorded overlap, rescue and aggregation; non_reference_binding names the differences."""
    from types import SimpleNamespace

    cfg = SimpleNamespace(**L.REFERENCE_BINDING)
    model = SimpleNamespace(config=cfg, leaf_embeddings=torch.zeros(2, 3),
                            language_info={"binding": dict(L.REFERENCE_BINDING)})
    assert L.binding_settings(model) == L.REFERENCE_BINDING and L.non_reference_binding(model) == {}
    model.language_info = {"binding": {**L.REFERENCE_BINDING, "aggregation": "mean", "association_threshold": 0.3}}
    assert L.non_reference_binding(model) == {"aggregation": "mean", "association_threshold": 0.3}
    model.language_info = {"aggregation": "attention", "association_overlap": "coverage",
                           "association_rescue": {"leaves_tried": 3, "leaves_rescued": 1}}
    assert L.non_reference_binding(model) == {"association_overlap": "coverage", "association_rescue": True}
    model.leaf_embeddings = None  # nothing bound: nothing to compare
    assert L.non_reference_binding(model) == {}
