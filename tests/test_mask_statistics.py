"""Per-mask statistics and the reference's mask filter (oig_nerfstudio.model.mask_statistics), by hand."""

import torch

from oig_nerfstudio.model import mask_statistics as MS


def test_mask_variance_is_the_channel_mean_and_filters_masks():
    """The reference's mask variance: per channel over the mask's pixels (population), then the MEAN over
    channels; masks above 0.006 are dropped unless larger than 0.8 x the view's largest mask.

    C = 2, a 1 x 12 row:
        mask 0, 2 px: ch0 {0.0, 0.2}, ch1 {0.5, 0.5}: variances 0.01 and 0 -> mean 0.005 <= 0.006: kept
                      (the SUM over channels, 0.01, would have dropped it)
        mask 1, 2 px: ch0 {0.0, 0.2}, ch1 {0.0, 0.2}: 0.01 and 0.01 -> 0.01 > 0.006: dropped
        mask 2, 8 px: ch0 four 0.0 and four 0.4 (variance 0.04), ch1 0.3 -> 0.02 > 0.006, but 8 px is the
                      largest mask (8 > 0.8 x 8 = 6.4): kept
        mask 3, no pixel: never kept
    """
    ch0 = [0.0, 0.2, 0.0, 0.2] + [0.0] * 4 + [0.4] * 4
    ch1 = [0.5, 0.5, 0.0, 0.2] + [0.3] * 8
    feat = torch.tensor([ch0, ch1]).T.reshape(1, 12, 2)
    mask = torch.tensor([[0, 0, 1, 1] + [2] * 8])
    means, var, counts = MS.mask_feature_statistics(feat, mask, 4)
    torch.testing.assert_close(means, torch.tensor([[0.1, 0.5], [0.1, 0.1], [0.2, 0.3], [0.0, 0.0]]))
    torch.testing.assert_close(var, torch.tensor([0.005, 0.01, 0.02, 0.0]))
    assert counts.tolist() == [2, 2, 8, 0]
    assert MS.keep_masks(var, counts).tolist() == [True, False, True, False]
    # mask 2 is no longer large when a 11-pixel mask exists (8 < 0.8 x 11 = 8.8): dropped too
    assert MS.keep_masks(var, torch.tensor([2, 2, 8, 11])).tolist() == [True, False, False, True]
    assert MS.keep_masks(var, counts, max_variance=float("inf")).tolist() == [True, True, True, False]
