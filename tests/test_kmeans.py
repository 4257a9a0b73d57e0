"""Tests of oig_nerfstudio.model.kmeans against the NumPy reference and on separable blobs."""

import numpy as np
import pytest
import torch

from oig_nerfstudio.model.kmeans import (
    kmeans,
    kmeans_init,
    kmeans_reference,
    order_free_cumsum,
    order_free_index_sum,
    segmented_kmeans,
)

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


def blobs(num_blobs=4, per_blob=150, dim=9, spread=0.05, seed=0, device="cpu"):
    """Well separated Gaussian blobs: centres ~ N(0, 5^2), points within 0.05 of them."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.randn(num_blobs, dim, generator=gen) * 5.0
    truth = torch.arange(num_blobs).repeat_interleave(per_blob)
    x = centres[truth] + spread * torch.randn(num_blobs * per_blob, dim, generator=gen)
    perm = torch.randperm(x.shape[0], generator=gen)
    return x[perm].to(device), truth[perm].to(device)


def same_partition(a: torch.Tensor, b: torch.Tensor) -> bool:
    """True iff the two labelings are equal up to a renaming of the clusters."""
    a, b = a.cpu().long(), b.cpu().long()
    pairs = torch.unique(a * (int(b.max()) + 1) + b)
    return len(pairs) == len(torch.unique(a)) == len(torch.unique(b))


@pytest.mark.parametrize("device", DEVICES)
def test_recovers_separated_blobs(device):
    x, truth = blobs(device=device)
    res = kmeans(x, k=4, iters=20, seed=0)  # k-means++ seeds one centre per blob here
    assert res.centers.shape == (4, 9) and res.labels.shape == (600,)
    assert same_partition(res.labels, truth)
    # inertia is the sum of squared distances to the assigned centres
    expected = (x - res.centers[res.labels]).square().sum()
    torch.testing.assert_close(res.inertia, expected, rtol=1e-4, atol=1e-4)


def test_equals_reference_with_same_init():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(400, 9, generator=gen)  # no structure: many iterations, many moves
    init = kmeans_init(x, 7, "kmeans++", seed=3)
    res = kmeans(x, 7, iters=30, init_centers=init)
    ref_centers, ref_labels, ref_inertia = kmeans_reference(x.numpy(), init.numpy(), iters=30)
    assert np.array_equal(res.labels.numpy(), ref_labels)
    np.testing.assert_allclose(res.centers.numpy(), ref_centers, rtol=1e-5, atol=1e-5)
    assert res.inertia.item() == pytest.approx(ref_inertia, rel=1e-4)


def test_random_init_equals_reference():
    # random init may seed two centres in one blob (why k-means++ is the default); the
    # algorithm must still be exactly Lloyd's from that start
    x, _ = blobs(seed=8)
    init = kmeans_init(x, 4, "random", seed=0)
    res = kmeans(x, 4, iters=20, seed=0, init="random")
    ref_centers, ref_labels, _ = kmeans_reference(x.numpy(), init.numpy(), iters=20)
    assert np.array_equal(res.labels.numpy(), ref_labels)
    np.testing.assert_allclose(res.centers.numpy(), ref_centers, rtol=1e-5, atol=1e-5)
    assert torch.bincount(res.labels, minlength=4).min() > 0


def test_own_init_equals_kmeans_init():
    x, _ = blobs(seed=2)
    res0 = kmeans(x, 5, iters=0, seed=7)
    torch.testing.assert_close(res0.centers, kmeans_init(x, 5, "kmeans++", seed=7))


def test_empty_cluster_is_reseeded_at_farthest_point_like_reference():
    x, _ = blobs(num_blobs=3, per_blob=50, dim=3, seed=4)
    init = torch.cat([x[:2], torch.full((1, 3), 1e3)])  # third centre far away: empty at once
    res = kmeans(x, 3, iters=10, init_centers=init)
    ref_centers, ref_labels, _ = kmeans_reference(x.numpy(), init.numpy(), iters=10)
    assert np.array_equal(res.labels.numpy(), ref_labels)
    np.testing.assert_allclose(res.centers.numpy(), ref_centers, rtol=1e-5, atol=1e-5)
    assert torch.bincount(res.labels, minlength=3).min() > 0  # no cluster stays empty


def test_empty_cluster_goes_to_the_origin_by_hand():
    """The official code's rule (``cluster_assign``: an empty cluster's sum 0 over count ~1e-6 = 0), worked out
    by hand on four 2-D points, starting from p0 and a far centre (10, 10):

        p0 (0, 0)   p1 (0.2, 0)   p2 (1, 2)   p3 (1.2, 2)
        iteration 1: all on c0 -> c0 = (0.6, 1.0); c1 empty -> (0, 0)
        iteration 2: p0, p1 nearer (0, 0) -> c1 = (0.1, 0); p2, p3 -> c0 = (1.1, 2.0); then a fixed point
    With one iteration the labels are the final assignment to ((0.6, 1), (0, 0)): [1, 1, 0, 0].
    The farthest-point rule re-seeds c1 at p3 instead and ends with the labels swapped.
    """
    x = torch.tensor([[0.0, 0.0], [0.2, 0.0], [1.0, 2.0], [1.2, 2.0]])
    init = torch.tensor([[0.0, 0.0], [10.0, 10.0]])
    res = kmeans(x, 2, iters=5, init_centers=init, empty="zero")
    assert res.labels.tolist() == [1, 1, 0, 0]
    torch.testing.assert_close(res.centers, torch.tensor([[1.1, 2.0], [0.1, 0.0]]))
    one = kmeans(x, 2, iters=1, init_centers=init, empty="zero")
    torch.testing.assert_close(one.centers, torch.tensor([[0.6, 1.0], [0.0, 0.0]]))
    assert one.labels.tolist() == [1, 1, 0, 0]
    far = kmeans(x, 2, iters=5, init_centers=init, empty="farthest")
    assert far.labels.tolist() == [0, 0, 1, 1]
    ref_centers, ref_labels, _ = kmeans_reference(x.numpy(), init.numpy(), iters=5, empty="zero")
    assert ref_labels.tolist() == [1, 1, 0, 0]
    np.testing.assert_allclose(ref_centers, [[1.1, 2.0], [0.1, 0.0]], atol=1e-12)


def test_zero_rule_equals_reference_with_far_centres():
    gen = torch.Generator().manual_seed(7)
    x = torch.rand(300, 9, generator=gen) + 2.0  # away from the origin: zeroed centres stay empty or capture
    init = torch.cat([kmeans_init(x, 5, "random", seed=1), torch.full((2, 9), 50.0)])
    res = kmeans(x, 7, iters=5, init_centers=init, empty="zero")
    ref_centers, ref_labels, _ = kmeans_reference(x.numpy(), init.numpy(), iters=5, empty="zero")
    assert np.array_equal(res.labels.numpy(), ref_labels)
    np.testing.assert_allclose(res.centers.numpy(), ref_centers, rtol=1e-5, atol=1e-5)
    assert torch.all(res.centers[torch.bincount(res.labels, minlength=7) == 0] == 0)


@pytest.mark.parametrize("device", DEVICES)
def test_deterministic_and_leaves_global_rng_alone(device):
    x, _ = blobs(num_blobs=6, seed=5, device=device)
    cpu_state = torch.get_rng_state()
    a = kmeans(x, 6, iters=5, seed=11)
    b = kmeans(x, 6, iters=5, seed=11)
    assert torch.equal(torch.get_rng_state(), cpu_state)
    assert torch.equal(a.centers, b.centers) and torch.equal(a.labels, b.labels)
    c = kmeans_init(x, 6, "random", seed=12)
    assert not torch.equal(kmeans_init(x, 6, "random", seed=11), c)


@pytest.mark.parametrize("device", DEVICES)
def test_order_free_sums_do_not_depend_on_the_order_of_the_additions(device):
    """The fixed-point sums give the same bits whatever the order of the rows (a float ``index_add_`` does not:
    adding 2000 values of mixed magnitude in two orders differs in the last bits, and on a GPU its atomics add
    in a run-dependent order), and agree with the float64 sum to float32 rounding."""
    g = torch.Generator().manual_seed(0)
    values = (torch.randn(2000, 5, generator=g) * torch.logspace(-3, 3, 2000)[:, None]).to(device)
    index = torch.randint(0, 7, (2000,), generator=g).to(device)
    perm = torch.randperm(2000, generator=g).to(device)
    a = order_free_index_sum(values, index, 7)
    b = order_free_index_sum(values[perm], index[perm], 7)
    assert torch.equal(a, b)
    exact = torch.zeros(7, 5, dtype=torch.float64, device=device).index_add_(0, index, values.double())
    torch.testing.assert_close(a.double(), exact, rtol=1e-6, atol=1e-6)
    plain = values.new_zeros(7, 5).index_add_(0, index, values)
    plain_perm = values.new_zeros(7, 5).index_add_(0, index[perm], values[perm])
    assert not torch.equal(plain, plain_perm)  # what the fixed point is for
    w = values[:, 0].abs().double()
    torch.testing.assert_close(order_free_cumsum(w), w.cumsum(0), rtol=1e-12, atol=1e-9)
    assert order_free_index_sum(values[:0], index[:0], 3).shape == (3, 5)
    assert torch.equal(order_free_index_sum(torch.zeros(4, 2), torch.zeros(4, dtype=torch.long), 2), torch.zeros(2, 2))


@pytest.mark.parametrize("device", DEVICES)
def test_centres_do_not_depend_on_the_order_of_the_points(device):
    """Bit-identical centres for the points in another order: the centres' member sums and the offsets are
    order-free, so no run (nor thread count, nor GPU scheduling) can change them."""
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(3000, 9, generator=g) * 10.0).to(device)
    perm = torch.randperm(3000, generator=g).to(device)
    init = x[:8].clone()
    a = kmeans(x, 8, iters=5, init_centers=init, empty="zero")
    b = kmeans(x[perm], 8, iters=5, init_centers=init, empty="zero")
    assert torch.equal(a.centers, b.centers) and torch.equal(a.labels[perm], b.labels)
    seg = torch.randint(0, 4, (3000,), generator=g).to(device)
    k = torch.tensor([3, 2, 3, 1], device=device)
    sa = segmented_kmeans(x[:, :6], seg, k, 3, iters=5, seed=1, init="random")
    sb = segmented_kmeans(x[perm, :6], seg[perm], k, 3, iters=5, init_centers=sa.centers, empty="zero")
    sc = segmented_kmeans(x[:, :6], seg, k, 3, iters=5, init_centers=sa.centers, empty="zero")
    assert torch.equal(sb.centers, sc.centers) and torch.equal(sc.labels[perm], sb.labels)


def test_chunking_does_not_change_the_result():
    gen = torch.Generator().manual_seed(6)
    x = torch.rand(300, 9, generator=gen)
    init = kmeans_init(x, 8, seed=0)
    a = kmeans(x, 8, iters=15, init_centers=init, chunk_size=7)
    b = kmeans(x, 8, iters=15, init_centers=init)
    assert torch.equal(a.labels, b.labels)
    torch.testing.assert_close(a.centers, b.centers)


def test_k_larger_than_n_is_clamped():
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]])
    res = kmeans(x, k=5)
    assert res.centers.shape == (3, 2)
    assert sorted(res.labels.tolist()) == [0, 1, 2]
    assert res.inertia.item() == pytest.approx(0.0, abs=1e-6)


def test_duplicate_points_do_not_crash():
    x = torch.ones(20, 3)
    res = kmeans(x, k=4, iters=5)
    assert res.centers.shape == (4, 3) and torch.isfinite(res.centers).all()
    assert res.inertia.item() == pytest.approx(0.0, abs=1e-6)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="N = 0"):
        kmeans(torch.zeros(0, 3), 2)
    with pytest.raises(ValueError, match="k must be >= 1"):
        kmeans(torch.rand(5, 3), 0)
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        kmeans(torch.rand(5), 2)
    with pytest.raises(ValueError, match="init"):
        kmeans(torch.rand(5, 3), 2, init="kmeans||")
    with pytest.raises(ValueError, match="init_centers"):
        kmeans(torch.rand(5, 3), 2, init_centers=torch.rand(2, 4))
    with pytest.raises(ValueError, match="empty"):
        kmeans(torch.rand(5, 3), 2, empty="nearest")


# ---- segmented k-means ---------------------------------------------------------------------------


def segmented_data(seed=0):
    """Three segments of 40, 25 and 60 points (interleaved), 6-D, uniform."""
    gen = torch.Generator().manual_seed(seed)
    segment = torch.cat([torch.full((40,), 0), torch.full((25,), 1), torch.full((60,), 2)])
    segment = segment[torch.randperm(len(segment), generator=gen)]
    x = torch.rand(len(segment), 6, generator=gen) + 3.0 * segment.unsqueeze(-1)
    return x, segment


def test_segmented_equals_per_segment_kmeans_with_same_init():
    x, segment = segmented_data()
    k = torch.tensor([2, 3, 4])
    kmax = 4
    init = torch.zeros(3, kmax, 6)
    for s in range(3):
        init[s, : k[s]] = kmeans_init(x[segment == s], int(k[s]), seed=s)
    res = segmented_kmeans(x, segment, k, kmax, iters=25, init_centers=init)
    assert res.valid.tolist() == [[True, True, False, False], [True, True, True, False], [True] * 4]
    for s in range(3):
        sel = segment == s
        single = kmeans(x[sel], int(k[s]), iters=25, init_centers=init[s, : k[s]])
        assert torch.equal(res.labels[sel], single.labels)
        torch.testing.assert_close(res.centers[s, : k[s]], single.centers, rtol=1e-5, atol=1e-5)
        ref_centers, ref_labels, _ = kmeans_reference(x[sel].numpy(), init[s, : k[s]].numpy(), iters=25)
        assert np.array_equal(res.labels[sel].numpy(), ref_labels)
    assert torch.all(res.centers[~res.valid] == 0)


def test_segmented_zero_rule_per_segment_like_reference():
    x, segment = segmented_data(seed=4)
    k = torch.tensor([3, 3, 3])
    init = torch.zeros(3, 3, 6)
    for s in range(3):
        pts = x[segment == s]
        init[s] = torch.stack([pts[0], pts[1], torch.full((6,), 1e3)])  # slot 2 empty at once: to the origin
    res = segmented_kmeans(x, segment, k, 3, iters=5, init_centers=init, empty="zero")
    for s in range(3):
        sel = segment == s
        single = kmeans(x[sel], 3, iters=5, init_centers=init[s], empty="zero")
        assert torch.equal(res.labels[sel], single.labels)
        ref_centers, ref_labels, _ = kmeans_reference(x[sel].numpy(), init[s].numpy(), iters=5, empty="zero")
        assert np.array_equal(res.labels[sel].numpy(), ref_labels)
        np.testing.assert_allclose(res.centers[s].numpy(), ref_centers, rtol=1e-5, atol=1e-5)


def test_segmented_empty_cluster_reseeded_per_segment_like_reference():
    x, segment = segmented_data(seed=1)
    k = torch.tensor([3, 3, 3])
    init = torch.zeros(3, 3, 6)
    for s in range(3):
        pts = x[segment == s]
        init[s] = torch.stack([pts[0], pts[1], torch.full((6,), 1e3)])  # slot 2 empty at once
    res = segmented_kmeans(x, segment, k, 3, iters=10, init_centers=init)
    for s in range(3):
        sel = segment == s
        ref_centers, ref_labels, _ = kmeans_reference(x[sel].numpy(), init[s].numpy(), iters=10)
        assert np.array_equal(res.labels[sel].numpy(), ref_labels)
        np.testing.assert_allclose(res.centers[s].numpy(), ref_centers, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_segmented_recovers_blobs_inside_segments(device):
    # segment s holds s + 1 blobs; each segment's clustering must find its own blobs
    xs, segs, truths = [], [], []
    for s in range(3):
        x, truth = blobs(num_blobs=s + 1, per_blob=40, dim=6, seed=10 + s)
        xs.append(x)
        segs.append(torch.full((len(x),), s))
        truths.append(truth)
    x, segment, truth = torch.cat(xs).to(device), torch.cat(segs).to(device), torch.cat(truths).to(device)
    res = segmented_kmeans(x, segment, torch.tensor([1, 2, 3]), kmax=3, iters=20, seed=0)
    for s in range(3):
        sel = segment == s
        assert int(res.labels[sel].max()) < s + 1
        assert same_partition(res.labels[sel], truth[sel])


def test_segmented_random_init_takes_distinct_members():
    x, segment = segmented_data(seed=2)
    res = segmented_kmeans(x, segment, torch.tensor([2, 3, 4]), 4, iters=0, init="random", seed=1)
    for s, k in enumerate([2, 3, 4]):
        members = x[segment == s]
        chosen = res.centers[s, :k]
        # every initial centre is a distinct member of its own segment
        match = (chosen.unsqueeze(1) - members.unsqueeze(0)).abs().amax(-1) < 1e-5
        assert match.any(1).all() and len(torch.unique(match.float().argmax(1))) == k


def test_segmented_clamps_k_to_members_and_handles_empty_segments():
    x = torch.rand(5, 6)
    segment = torch.tensor([0, 0, 2, 2, 2])  # segment 1 has no point, segment 0 only 2
    res = segmented_kmeans(x, segment, torch.tensor([3, 3, 2]), kmax=3)
    assert res.valid.tolist() == [[True, True, False], [False, False, False], [True, True, False]]
    assert res.labels[:2].tolist() in ([0, 1], [1, 0])
    assert torch.all(res.centers[1] == 0)


def test_segmented_deterministic():
    x, segment = segmented_data(seed=3)
    cpu_state = torch.get_rng_state()
    a = segmented_kmeans(x, segment, torch.tensor([2, 3, 4]), 4, seed=5)
    b = segmented_kmeans(x, segment, torch.tensor([2, 3, 4]), 4, seed=5)
    assert torch.equal(torch.get_rng_state(), cpu_state)
    assert torch.equal(a.labels, b.labels) and torch.equal(a.centers, b.centers)


def test_segmented_bad_inputs_raise():
    x, segment = segmented_data()
    with pytest.raises(ValueError, match="1..kmax"):
        segmented_kmeans(x, segment, torch.tensor([2, 5, 1]), kmax=4)
    with pytest.raises(ValueError, match="1..kmax"):
        segmented_kmeans(x, segment, torch.tensor([0, 1, 1]), kmax=4)
    with pytest.raises(ValueError, match=r"\[0, S\)"):
        segmented_kmeans(x, segment, torch.tensor([1, 1]), kmax=4)
    with pytest.raises(ValueError, match=r"segment must be \[N\]"):
        segmented_kmeans(x, segment[:-1], torch.tensor([1, 1, 1]), kmax=4)
    with pytest.raises(ValueError, match="N = 0"):
        segmented_kmeans(torch.zeros(0, 6), torch.zeros(0, dtype=torch.long), torch.tensor([1]), kmax=1)
