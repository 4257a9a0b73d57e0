"""Tests of oig_nerfstudio.query.session: the leaf centres and numbers a session feeds the query rule."""

from types import SimpleNamespace

import torch
import torch.nn.functional as F

from oig_nerfstudio.query.field import QueryConfig, TextEncoder
from oig_nerfstudio.query.session import QuerySession


def stub_model():
    """4 leaves of 2 Gaussians each; k1 = 3 roots, k2 = 2 slots: leaf numbers 0, 1, 2, 4."""
    emb = F.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.1], [1.0, 0.2], [1.0, 0.3]]), dim=-1)  # leaf 0 best
    leaf_ids = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    # raw features: leaf 1's mean is 0.85 from leaf 0's, leaf 2's 0.95, leaf 3's 0.5
    raw = torch.zeros(8, 6)
    raw[2:4, 0] = 0.85
    raw[4, 0], raw[5, 0] = 0.9, 1.0
    raw[6:8, 1] = 0.5
    book = SimpleNamespace(
        leaf_ids=leaf_ids,
        num_leaves=4,
        leaf_centers=torch.tensor([[0.0] * 6, [0.05] * 6, [0.5] * 6, [0.5] * 6]),  # codebook space
        fine_centers=torch.zeros(3, 2, 6),
        leaf_to_coarse=torch.tensor([0, 0, 1, 2]),
        leaf_to_fine=torch.tensor([0, 1, 0, 0]),
    )
    return SimpleNamespace(codebook=book, leaf_embeddings=emb, leaf_valid=torch.ones(4, dtype=torch.bool),
                           ins_feat=raw, device=torch.device("cpu"), config=SimpleNamespace(query_neighbours=True),
                           query_state=None, gaussian_mask_votes=torch.zeros(8, 2, dtype=torch.int32))  # seen nowhere


def test_session_uses_raw_centres_and_reference_numbers():
    enc = TextEncoder(table={"thing": torch.tensor([1.0, 0.0])})
    session = QuerySession(stub_model(), enc)
    # raw centres: leaves 1 (0.85) and 3 (0.5) are within 0.9, leaf 2 (0.95) is not; leaf 3 is
    # number 4 = 0 + k2 + 2, 4 - 0 >= k2 = 2: the signed condition drops it
    assert session.query("thing").selected_leaves.tolist() == [0, 1]
    session.config = QueryConfig(neighbour_id_rule="none")
    assert session.query("thing").selected_leaves.tolist() == [0, 1, 3]
    # the earlier rule on the codebook's centres: leaf 1 is 0.05 away (mean abs), the others 0.5
    session.config = QueryConfig.earlier()
    assert session.query("thing").selected_leaves.tolist() == [0, 1]
    assert session.query("thing", neighbours=False).selected_leaves.tolist() == [0]


def test_default_rule_is_whole_objects_only_for_a_coverage_bound_model():
    """A model bound with the IoU (or before the option existed) gets the reference rule; one bound with the
    coverage overlap the whole-object rule: leaf 2 (cosine 0.98 with leaf 0's language) and leaf 3 (0.96)
    join through the language expansion although the reference rule leaves them out."""
    from oig_nerfstudio.query.session import default_query_config

    enc = TextEncoder(table={"thing": torch.tensor([1.0, 0.0])})
    model = stub_model()
    assert QuerySession(model, enc).config == QueryConfig()
    model.language_info = {"association_overlap": "iou"}
    assert default_query_config(model) == QueryConfig()
    early = QuerySession(model, enc)  # made before the binding (the viewer's): follows the model's binding
    model.language_info = {"association_overlap": "coverage"}
    assert early.config == QueryConfig.whole_objects()
    session = QuerySession(model, enc)
    assert session.config == QueryConfig.whole_objects() and session.config.language_expansion == 0.9
    assert session.config.mask_consistency == 0.3
    assert session.query("thing").selected_leaves.tolist() == [0, 1, 2, 3]
    assert QuerySession(model, enc, QueryConfig()).query("thing").selected_leaves.tolist() == [0, 1]
    model.language_info = {"association_overlap": "visible_coverage"}
    assert default_query_config(model) == QueryConfig.whole_objects()


def test_mask_consistency_drops_the_gaussians_outside_their_leafs_masks():
    """Votes [visible, inside] per Gaussian: Gaussian 1 (leaf 0) was seen in 4 views and inside its leaf's
    mask in 1, so mask_consistency 0.5 drops it; Gaussian 3 (leaf 1) inside in 1 of 1 view stays. The leaves
    selected are unchanged. A model without votes is not filtered, with a warning."""
    import warnings

    import pytest

    enc = TextEncoder(table={"thing": torch.tensor([1.0, 0.0])})
    model = stub_model()
    model.gaussian_mask_votes = torch.tensor([[4, 4], [4, 1], [0, 0], [1, 1], [0, 0], [0, 0], [0, 0], [0, 0]],
                                             dtype=torch.int32)
    plain = QuerySession(model, enc).query("thing")
    assert plain.selected.tolist() == [True] * 4 + [False] * 4
    session = QuerySession(model, enc, QueryConfig(mask_consistency=0.5))
    res = session.query("thing")
    assert res.selected_leaves.tolist() == [0, 1]
    assert res.selected.tolist() == [True, False, True, True] + [False] * 4
    model.gaussian_mask_votes = None
    with pytest.warns(RuntimeWarning, match="without mask votes"):
        assert session.query("thing").selected.tolist() == plain.selected.tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per session
        session.query("thing")
