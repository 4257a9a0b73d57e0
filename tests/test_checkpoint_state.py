"""Tests of oig_nerfstudio.model.checkpoint_state: the load-time checks of a checkpoint, on the trained tiny
SYNTHETIC scene (the extra state's round trip through a resumed run is tests/test_pipeline.py's)."""

import pytest
import torch


def test_a_checkpoint_with_non_finite_values_is_refused_naming_the_parameter(trained_pipeline):
    model = trained_pipeline.model
    state = model.state_dict()
    means = model.gauss_params["means"].detach().clone()
    bad = dict(state)
    bad["gauss_params.opacities"] = state["gauss_params.opacities"].clone()
    bad["gauss_params.opacities"][3] = float("nan")
    with pytest.raises(ValueError, match=r"gauss_params.opacities holds NaN or infinite values \(row 3, 1 of"):
        model.load_state_dict(bad)
    extra = dict(state["_extra_state"])
    extra["leaf_embeddings"] = extra["leaf_embeddings"].clone()
    row = int(torch.nonzero(extra["leaf_valid"])[0])
    extra["leaf_embeddings"][row, 0] = float("inf")
    with pytest.raises(ValueError, match=rf"leaf_embeddings holds NaN or infinite values \(row {row},"):
        model.load_state_dict({**state, "_extra_state": extra})
    assert torch.equal(model.gauss_params["means"], means)  # refused before anything was replaced
