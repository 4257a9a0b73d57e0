"""Tests of oig_nerfstudio.query.field: the leaf-selection rule of a text query, on hand-made leaves.

Expected selections are worked out from the official rule (``render_lerf_by_text.py``): leaves
matched in fewer than 5 views have their language zeroed (score 0); the best leaf, plus every
other leaf among the 10 best whose raw leaf centre is within L2 0.9 of the best one's and whose
number (root * k2 + slot) is below the best one's + k2.
"""

import json

import pytest
import torch
import torch.nn.functional as F

from oig_nerfstudio.model.aggregation import aggregate_leaves
from oig_nerfstudio.query.field import (
    QueryConfig,
    QueryError,
    TextEncoder,
    label_points,
    language_neighbours,
    leaf_mean_features,
    nearest_labelled,
    nearest_labelled_reference,
    point_labels,
    query_leaves,
    reference_leaf_numbers,
)

D = 8


def unit(*components):
    v = torch.zeros(D)
    for i, c in enumerate(components):
        v[i] = c
    return F.normalize(v, dim=0)


def along(dist, dim=6):
    """A leaf centre at L2 distance ``dist`` from the origin (on the first axis)."""
    c = torch.zeros(dim)
    c[0] = dist
    return c


def test_leaf_seen_in_four_views_gets_no_score():
    text = unit(1.0)
    # leaf 0: matched in 4 views with the text's own direction; leaf 1: 5 views, a bit off.
    feats = torch.stack([unit(1.0)] * 4 + [unit(1.0, 0.5)] * 5)
    leaf_of_match = torch.tensor([0] * 4 + [1] * 5)
    agg = aggregate_leaves(feats, leaf_of_match, 2, method="mean", min_views=5)
    assert agg.valid.tolist() == [False, True]
    leaf_ids = torch.tensor([0, 0, 1, 1, 1])
    res = query_leaves(text, agg.embeddings, agg.valid, leaf_ids, neighbours=False)
    assert res.best_leaf == 1
    assert res.scores[0].item() == 0.0  # the reference's zeroed feature: cosine 0
    assert res.selected.tolist() == [False, False, True, True, True]
    # relevancy is over the leaves with language only
    assert res.relevancy[:2].tolist() == [0.0, 0.0]


def test_unbound_leaf_scores_zero_or_is_excluded():
    # every bound leaf is opposite to the text: the reference's unbound leaf (score 0) wins
    emb = torch.stack([torch.zeros(D), -unit(1.0), -unit(1.0, 1.0)])
    valid = torch.tensor([False, True, True])
    leaf_ids = torch.arange(3)
    text = unit(1.0)
    assert query_leaves(text, emb, valid, leaf_ids, neighbours=False).best_leaf == 0
    excluded = QueryConfig(unbound_leaves="excluded")
    res = query_leaves(text, emb, valid, leaf_ids, neighbours=False, config=excluded)
    assert res.best_leaf == 2 and res.scores[0].item() == float("-inf")


def scored_leaves(n):
    """n bound leaves whose scores fall with the index (leaf 0 best)."""
    emb = torch.stack([unit(1.0, 0.1 * i) for i in range(n)])
    return emb, torch.ones(n, dtype=torch.bool), torch.arange(n), unit(1.0)


def test_neighbours_within_l2_0_9_of_the_best_centre():
    emb, valid, leaf_ids, text = scored_leaves(4)
    # leaf 1 at L2 0.85 from the best leaf's raw centre, leaf 2 at 0.95, leaf 3 at exactly 0.9
    centers = torch.stack([along(0.0), along(0.85), along(0.95), along(0.9)])
    res = query_leaves(text, emb, valid, leaf_ids, centers)
    assert res.selected_leaves.tolist() == [0, 1]  # strictly below 0.9
    # the earlier rule (mean absolute difference <= 0.1): 0.85 / 6 = 0.142 is too far
    old = query_leaves(text, emb, valid, leaf_ids, centers, config=QueryConfig.earlier())
    assert old.selected_leaves.tolist() == [0]
    # L2 in 6-D, not per axis: (0.5, 0.5, 0.5, 0, 0, 0) is 0.866 away, (0.4,) * 6 is 0.980 away
    centers = torch.stack([torch.zeros(6), torch.tensor([0.5, 0.5, 0.5, 0, 0, 0.0]), torch.full((6,), 0.4),
                           along(5.0)])
    assert query_leaves(text, emb, valid, leaf_ids, centers).selected_leaves.tolist() == [0, 1]


def test_only_the_ten_best_are_candidates():
    emb, valid, leaf_ids, text = scored_leaves(12)
    centers = torch.zeros(12, 6)  # all at distance 0
    res = query_leaves(text, emb, valid, leaf_ids, centers)
    assert res.selected_leaves.tolist() == list(range(10))  # leaves 10 and 11 rank 11th and 12th
    assert query_leaves(text, emb, valid, leaf_ids, centers,
                        config=QueryConfig(top_k=3)).selected_leaves.tolist() == [0, 1, 2]
    assert query_leaves(text, emb, valid, leaf_ids, centers, neighbours=False).selected_leaves.tolist() == [0]


def test_signed_leaf_number_condition():
    """The reference's ``candidate_id - max_id < leaf_num`` is signed: a candidate numbered far below the best
    leaf (an earlier root) passes however far it is; only numbers k2 or more above the best's fail. Leaf 5
    (18 below the best) tells the signed test from ``abs(number - best) < k2``, which would drop it."""
    # k2 = 10; leaf numbers root * 10 + slot. The best leaf is number 23 (root 2, slot 3).
    numbers = torch.tensor([23, 15, 29, 32, 34, 45, 5])
    emb, valid, leaf_ids, text = scored_leaves(7)
    centers = torch.zeros(7, 6)
    kw = dict(leaf_numbers=numbers, slots_per_root=10)
    # reference: number - 23 < 10: 15 (-8), 29 (6), 32 (9) and 5 (-18) pass; 34 (11) and 45 (22) do not
    ref = query_leaves(text, emb, valid, leaf_ids, centers, **kw)
    assert ref.best_leaf == 0
    assert sorted(numbers[ref.selected_leaves].tolist()) == [5, 15, 23, 29, 32]
    same = query_leaves(text, emb, valid, leaf_ids, centers, config=QueryConfig(neighbour_id_rule="same_root"), **kw)
    assert sorted(numbers[same.selected_leaves].tolist()) == [23, 29]
    none = query_leaves(text, emb, valid, leaf_ids, centers, config=QueryConfig(neighbour_id_rule="none"), **kw)
    assert sorted(numbers[none.selected_leaves].tolist()) == [5, 15, 23, 29, 32, 34, 45]
    # without leaf numbers there is no number condition
    assert query_leaves(text, emb, valid, leaf_ids, centers).selected_leaves.tolist() == list(range(7))


def test_leaf_numbers_and_raw_centres():
    assert reference_leaf_numbers(torch.tensor([0, 0, 2, 5]), torch.tensor([0, 3, 1, 9]), 10).tolist() == [0, 3, 21, 59]
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [10.0, 0.0], [7.0, 7.0]])
    ids = torch.tensor([0, 0, 2, 2])
    torch.testing.assert_close(leaf_mean_features(feats, ids, 4),
                               torch.tensor([[2.0, 3.0], [0.0, 0.0], [8.5, 3.5], [0.0, 0.0]]))


def test_language_expansion_selects_every_leaf_with_the_best_ones_language():
    """Five leaves: 0, 2 and 3 bound to one object's language (2 and 3 at cosines 0.98 and 0.8 with 0's),
    1 to another object's, 4 unbound. The text is closest to leaf 0; at 0.9 the expansion adds leaf 2,
    at 0.7 leaves 2 and 3, never 1 (cosine 0) or the unbound leaf 4; off, the best leaf alone."""
    a, b = unit(1.0), unit(0.0, 1.0)
    c2 = unit(0.98, (1 - 0.98 ** 2) ** 0.5)
    c3 = unit(0.8, 0.0, 0.6)
    emb = torch.stack([a, b, c2, c3, torch.zeros(D)])
    valid = torch.tensor([True, True, True, True, False])
    leaf_ids = torch.tensor([0, 0, 1, 2, 3, 4])
    text = unit(1.0, 0.0, 0.0, 0.3)
    off = query_leaves(text, emb, valid, leaf_ids, neighbours=False)
    assert off.selected_leaves.tolist() == [0]
    res = query_leaves(text, emb, valid, leaf_ids, neighbours=False, config=QueryConfig(language_expansion=0.9))
    assert res.best_leaf == 0 and res.selected_leaves.tolist() == [0, 2]
    assert res.selected.tolist() == [True, True, False, True, False, False]
    res = query_leaves(text, emb, valid, leaf_ids, neighbours=False, config=QueryConfig(language_expansion=0.7))
    assert res.selected_leaves.tolist() == [0, 2, 3]
    assert language_neighbours(emb, valid, 4, 0.5).numel() == 0  # an unbound best leaf has no language
    with pytest.raises(QueryError, match="cosine"):
        language_neighbours(emb, valid, 0, 1.5)


def test_query_errors():
    emb, valid, leaf_ids, text = scored_leaves(3)
    with pytest.raises(QueryError, match="language"):
        query_leaves(text, emb, torch.zeros(3, dtype=torch.bool), leaf_ids)
    with pytest.raises(QueryError, match="dimensions"):
        query_leaves(torch.ones(D + 1), emb, valid, leaf_ids)
    with pytest.raises(QueryError, match="neighbour_metric"):
        query_leaves(text, emb, valid, leaf_ids, torch.zeros(3, 6), config=QueryConfig(neighbour_metric="cos"))


def test_label_points_unbound_leaves_tie():
    emb = torch.stack([unit(1.0), torch.zeros(D)])
    scores = label_points(torch.stack([unit(0.0, 1.0), unit(1.0)]), emb, torch.tensor([True, False]), torch.tensor([0, 1, 1]))
    assert scores.argmax(1).tolist() == [1, 0, 0]
    assert scores[1].tolist() == [-1.0, -1.0]


def test_point_labels_give_unbound_leaves_no_label():
    emb = torch.stack([unit(1.0), torch.zeros(D)])
    scores = label_points(torch.stack([unit(0.0, 1.0), unit(1.0)]), emb, torch.tensor([True, False]), torch.tensor([0, 1, 1]))
    labels, best = point_labels(scores, torch.tensor([True, False, False]))
    assert labels.tolist() == [1, -1, -1] and best.tolist() == [pytest.approx(1.0), -1.0, -1.0]


def test_nearest_labelled_equals_the_brute_force_reference():
    g = torch.Generator().manual_seed(0)
    means = torch.rand(3000, 3, generator=g) * torch.tensor([4.0, 1.0, 0.5])
    labelled = torch.rand(3000, generator=g) < 0.1
    fast, ref = nearest_labelled(means, labelled), nearest_labelled_reference(means, labelled, chunk=512)
    assert torch.equal(fast, ref)
    assert bool(labelled[fast].all())
    assert torch.equal(fast[labelled], torch.nonzero(labelled).squeeze(1))  # a labelled Gaussian is its own nearest
    with pytest.raises(QueryError, match="no Gaussian has a label"):
        nearest_labelled(means, torch.zeros(3000, dtype=torch.bool))


def test_text_table_with_the_reference_keys(tmp_path):
    # the official table's form: {text: [floats]}, keys as queried (NYU40 spellings, mixed case)
    path = tmp_path / "text_features_oig.json"
    path.write_text(json.dumps({"showercurtain": [1.0, 0.0, 0.0], "Stainless steel pots": [0.0, 2.0, 0.0]}))
    enc = TextEncoder.from_table(path)
    assert enc.texts == ["showercurtain", "Stainless steel pots"]
    torch.testing.assert_close(enc.encode(["Stainless steel pots"]), torch.tensor([[0.0, 1.0, 0.0]]))
    with pytest.raises(QueryError, match="shower curtain"):
        enc.encode(["shower curtain"])


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
def test_text_table_with_non_finite_values_is_refused_naming_the_file(tmp_path, bad):
    path = tmp_path / "table.json"
    path.write_text('{"chair": [1.0, 0.0], "table": [0.5, %s]}' % bad)  # JSON as Python's json writes NaN
    with pytest.raises(QueryError, match=r"table\.json: the embedding of 'table' holds NaN or infinite values \(at index 1\)"):
        TextEncoder.from_table(path)
