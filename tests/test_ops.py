"""Point kernels against their torch twins, scipy, and float64 finite differences."""

import numpy as np
import pytest
import torch
from conftest import DEVICES
from scipy.spatial import cKDTree

import warpgs as wg
from warpgs.core.ops import neighbors as neighbor_ops
from warpgs.kernels import reference as ref
from warpgs.utils.checks import trusted_values

ops = wg.ops


def _point_sets():
    gen = torch.Generator().manual_seed(1)
    uniform = torch.rand(400, 3, generator=gen) * 0.5
    centres = torch.rand(5, 3, generator=gen)
    clustered = (centres[torch.randint(0, 5, (400,), generator=gen)] + 0.02 * torch.randn(400, 3, generator=gen))
    duplicated = torch.cat([uniform[:100]] * 3)
    return {"uniform": uniform, "clustered": clustered, "duplicated": duplicated}


def _assert_same_neighbour_sets(idx, d2, points, queries, k, radius):
    """Compare with cKDTree: distances must agree; index sets may differ only among equal distances."""
    tree = cKDTree(points.cpu().double().numpy())
    dd, ii = tree.query(queries.cpu().double().numpy(), k=k, distance_upper_bound=radius)
    dd, ii = np.atleast_2d(dd), np.atleast_2d(ii)
    ours_d = np.sqrt(d2.cpu().double().numpy())
    assert np.array_equal(np.isinf(dd), np.isinf(ours_d))
    fin = np.isfinite(dd)
    assert np.allclose(ours_d[fin], dd[fin], atol=1e-6)
    idx = idx.cpu().numpy()
    assert np.all((idx == -1) == ~fin)
    for q in range(len(idx)):
        a, b = set(idx[q][fin[q]]), set(ii[q][fin[q]])
        if a != b:  # allowed only for ties at the k-th distance
            kth = ours_d[q][fin[q]].max()
            for j in a ^ b:
                gap = np.linalg.norm(points[j].cpu().double().numpy() - queries[q].cpu().double().numpy())
                assert abs(gap - kth) < 1e-6


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["uniform", "clustered", "duplicated"])
def test_knn_matches_kdtree(device, kind):
    points = _point_sets()[kind].to(device)
    for k, radius in [(16, 0.08), (4, 0.03), (32, 10.0)]:
        idx, d2 = ops.knn(points, k, radius)
        assert idx.shape == (len(points), k) and idx.dtype == torch.int64
        _assert_same_neighbour_sets(idx, d2, points, points, k, radius)
        assert bool((d2.diff(dim=1)[torch.isfinite(d2[:, 1:])] >= 0).all())  # sorted
        ridx, rd2 = ref.knn(points, k, radius)
        assert torch.allclose(d2, rd2, atol=1e-6, equal_nan=True) or torch.equal(torch.isinf(d2), torch.isinf(rd2))


@pytest.mark.parametrize("device", DEVICES)
def test_knn_staged_search_is_exact_where_the_radius_holds_many_points(device):
    """A dense surface (each radius / 2 holds hundreds of points) takes the staged search, a sparse
    cloud one stage. Every stage count gives the same lists (ties broken by index) as cKDTree."""
    gen = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(torch.arange(60.0), torch.arange(60.0), indexing="ij"), -1).reshape(-1, 2)
    surface = torch.cat([grid * 0.002, torch.zeros(len(grid), 1)], 1)  # 2 mm lattice: ties everywhere
    sparse = torch.rand(800, 3, generator=gen)
    for points, radius, staged in [(surface, 0.03, True), (sparse, 0.12, False)]:
        points = points.to(device)
        assert (ops.knn_stages(points, 16, radius) > 1) == staged
        idx, d2 = ops.knn(points, 16, radius)
        _assert_same_neighbour_sets(idx, d2, points, points, 16, radius)
        for stages in range(1, neighbor_ops.KNN_MAX_STAGES + 1):
            other = ops.knn(points, 16, radius, stages=stages)
            assert torch.equal(other[0], idx) and torch.equal(other[1], d2), stages
        queries = points[::7] + 0.001
        cross = ops.knn(points, 16, radius, queries=queries)
        for stages in range(1, neighbor_ops.KNN_MAX_STAGES + 1):
            other = ops.knn(points, 16, radius, queries=queries, stages=stages)
            assert torch.equal(other[0], cross[0]) and torch.equal(other[1], cross[1]), stages


@pytest.mark.parametrize("device", DEVICES)
def test_knn_is_exact_in_every_stage_count_far_from_the_scene_origin(device):
    """A dense slab 5 km from its scene's first point: float32 cell coordinates there are off by a
    fraction of the small cells of many stages, which the boxes and cell skips must allow for."""
    gen = torch.Generator().manual_seed(6)
    slab = torch.rand(3000, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.1, 0.1, 0.002],
                                                                                  dtype=torch.float64)
    points = torch.cat([torch.zeros(1, 3, dtype=torch.float64), slab + 3000.0]).to(device)
    one = ops.knn(points, 32, 0.05, stages=1)
    # float32 coordinates 5 km out are 0.24 mm apart: distances agree with float64 ones that closely
    assert torch.allclose(one[1][1:].double(), ref.knn(points, 32, 0.05)[1][1:].double(), atol=1e-4 * 0.05)
    for stages in range(2, neighbor_ops.KNN_MAX_STAGES + 1):
        idx, d2 = ops.knn(points, 32, 0.05, stages=stages)
        assert torch.equal(idx, one[0]) and torch.equal(d2, one[1]), stages


@pytest.mark.parametrize("device", DEVICES)
def test_knn_grid_sorted_once_serves_every_search_alike(device):
    """Searches through one knn_grid give the lists of searches that sort the points themselves:
    self and cross queries, several k, packed scenes; a grid of other points or radius is refused."""
    gen = torch.Generator().manual_seed(8)
    points = (torch.rand(2000, 3, generator=gen) * torch.tensor([0.2, 0.2, 0.02])).to(device)
    queries = (torch.rand(300, 3, generator=gen) * 0.2).to(device)
    offsets = torch.tensor([0, 1200, 2000], device=device)
    qoff = torch.tensor([0, 100, 300], device=device)
    for stages in (1, 3, neighbor_ops.KNN_MAX_STAGES):
        grid = ops.knn_grid(points, 0.05, stages, offsets=offsets)
        for k in (1, 8, 32):
            for kwargs in [dict(), dict(queries=queries, query_offsets=qoff)]:
                alone = ops.knn(points, k, 0.05, offsets=offsets, stages=stages, **kwargs)
                shared = ops.knn(points, k, 0.05, offsets=offsets, grid=grid, **kwargs)
                assert torch.equal(alone[0], shared[0]) and torch.equal(alone[1], shared[1]), (stages, k)
    grid = ops.knn_grid(points, 0.05, 3, offsets=offsets)
    with pytest.raises(ValueError, match="grid: built from other points"):
        ops.knn(points.clone(), 4, 0.05, offsets=offsets, grid=grid)
    with pytest.raises(ValueError, match="grid: built for radius 0.05 in 3 stages, searched with radius 0.06$"):
        ops.knn(points, 4, 0.06, offsets=offsets, grid=grid)
    with pytest.raises(ValueError, match="grid: built for radius 0.05 in 3 stages"):
        ops.knn(points, 4, 0.05, offsets=offsets, stages=2, grid=grid)
    with pytest.raises(TypeError, match="grid: expected a KnnGrid"):
        ops.knn(points, 4, 0.05, offsets=offsets, grid=object())
    points.add_(0.001)
    with pytest.raises(ValueError, match="grid: its points were changed in place"):
        ops.knn(points, 4, 0.05, offsets=offsets, grid=grid)


@pytest.mark.parametrize("device", DEVICES)
def test_shell_counts_match_reference(device):
    """The stage plan's counts within radius / 2^j, scenes apart, self and cross queries."""
    gen = torch.Generator().manual_seed(4)
    points = (torch.rand(3000, 3, generator=gen) * torch.tensor([0.3, 0.3, 0.01])).to(device)
    queries = (torch.rand(200, 3, generator=gen) * 0.3).to(device)
    offsets = torch.tensor([0, 1800, 3000], device=device)
    qoff = torch.tensor([0, 120, 200], device=device)
    radius = 0.1
    for kwargs in [dict(), dict(offsets=offsets, queries=queries, query_offsets=qoff)]:
        pts, qs, _ = neighbor_ops._prepare_search(points, radius, kwargs.get("offsets"), kwargs.get("queries"),
                                               kwargs.get("query_offsets"))
        with wg.utils.bridge.torch_stream(pts.device) as wd:
            grid = neighbor_ops._cell_grid(pts, radius, radius, wd)
            counts = neighbor_ops._shell_counts(grid, qs, radius, wd)
        expected = ref.shell_counts(points, radius, neighbor_ops.KNN_MAX_STAGES, **kwargs)
        assert torch.equal(counts.cpu(), expected.cpu())
        assert int(counts[:, 0].max()) > 100 and int(counts[:, -1].min()) <= 1  # dense to empty shells


def test_knn_stage_plan_starts_small_only_where_balls_hold_k():
    """Balls that all hold many more than k points: start from the smallest; balls below k inside
    the radius: one stage (a staged search would only rescan)."""
    k = 16
    dense = (torch.tensor([4.0 ** -j for j in range(neighbor_ops.KNN_MAX_STAGES)]) * 1e6).int()[None].expand(50, -1)
    assert int(neighbor_ops._stage_costs(dense, k).argmin()) + 1 == neighbor_ops.KNN_MAX_STAGES
    sparse = torch.tensor([[k - 1] + [0] * (neighbor_ops.KNN_MAX_STAGES - 1)]).expand(50, -1)
    assert int(neighbor_ops._stage_costs(sparse, k).argmin()) + 1 == 1


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_knn_warp_per_query_matches_thread_per_query(monkeypatch):
    """On CUDA few queries get a warp each (lanes split the cells, lists merged by warp_min):
    the same lists, ties included, as a thread per query, for self and cross searches."""
    gen = torch.Generator().manual_seed(9)
    surface = torch.rand(20000, 3, generator=gen) * torch.tensor([0.3, 0.3, 0.0])  # dense: staged search
    points = torch.cat([surface, torch.rand(3000, 3, generator=gen)]).cuda()
    queries = (torch.rand(999, 3, generator=gen) * 0.3).cuda()
    offsets = torch.tensor([0, 15000, 23000], device="cuda")
    qoff = torch.tensor([0, 500, 999], device="cuda")
    for kwargs in [dict(), dict(queries=queries), dict(offsets=offsets, queries=queries, query_offsets=qoff)]:
        for k, radius in [(16, 0.03), (32, 0.2), (5, 0.004)]:
            for stages in [None, *range(1, neighbor_ops.KNN_MAX_STAGES + 1)]:  # lists kept across stages
                monkeypatch.setattr(neighbor_ops, "KNN_WARP_QUERIES", 10**9)
                warp_idx, warp_d2 = ops.knn(points, k, radius, stages=stages, **kwargs)
                monkeypatch.setattr(neighbor_ops, "KNN_WARP_QUERIES", 0)
                thread_idx, thread_d2 = ops.knn(points, k, radius, stages=stages, **kwargs)
                assert torch.equal(warp_idx, thread_idx) and torch.equal(warp_d2, thread_d2), (kwargs.keys(), k, stages)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_keeps_packed_scenes_apart_and_takes_queries(device):
    a = torch.rand(100, 3) * 0.2
    points = torch.cat([a, a + 0.001]).to(device)  # scene 1 overlaps scene 0 in space
    offsets = torch.tensor([0, 100, 200], device=device)
    idx, d2 = ops.knn(points, 8, 0.1, offsets=offsets)
    scene = torch.arange(200, device=device) // 100
    valid = idx >= 0
    assert bool((scene[idx.clamp_min(0)][valid] == scene[:, None].expand_as(idx)[valid]).all())
    ridx, rd2 = ref.knn(points, 8, 0.1, offsets=offsets)
    assert torch.equal(torch.isinf(d2), torch.isinf(rd2)) and torch.allclose(d2[valid], rd2[valid], atol=1e-6)
    # Coarse queries against dense sources, per scene.
    queries = torch.rand(30, 3, device=device) * 0.2
    qoff = torch.tensor([0, 10, 30], device=device)
    idx, d2 = ops.knn(points, 5, 0.05, offsets=offsets, queries=queries, query_offsets=qoff)
    ridx, rd2 = ref.knn(points, 5, 0.05, offsets=offsets, queries=queries, query_offsets=qoff)
    assert torch.equal(torch.isinf(d2), torch.isinf(rd2))
    fin = torch.isfinite(d2)
    assert torch.allclose(d2[fin], rd2[fin], atol=1e-6)
    qscene = (torch.arange(30, device=device) >= 10).long()
    assert bool((scene[idx.clamp_min(0)][idx >= 0] == qscene[:, None].expand_as(idx)[idx >= 0]).all())


@pytest.mark.parametrize("device", DEVICES)
def test_radius_neighbors_match_reference(device):
    points = _point_sets()["clustered"].to(device)
    offsets = torch.tensor([0, 150, 400], device=device)
    idx, splits = ops.radius_neighbors(points, 0.03, offsets=offsets)
    ridx, rsplits = ref.radius_neighbors(points, 0.03, offsets=offsets)
    assert torch.equal(splits, rsplits)
    for q in range(len(points)):
        assert sorted(idx[splits[q]:splits[q + 1]].tolist()) == ridx[rsplits[q]:rsplits[q + 1]].tolist()


@pytest.mark.parametrize("device", DEVICES)
def test_voxel_clusters_pool_and_unpool(device):
    gen = torch.Generator().manual_seed(2)
    points = (torch.rand(300, 3, generator=gen, dtype=torch.float64) - 0.5).to(device)
    groups = torch.randint(0, 3, (300,), generator=gen).to(device)
    cluster, nc = ops.voxel_clusters(points, 0.05, groups)
    rcluster, rnc = ref.voxel_clusters(points, 0.05, groups)
    assert nc == rnc and torch.equal(cluster, rcluster)
    # Every cluster lies in one group and one cell.
    cells = torch.floor(points / 0.05).long()
    for c in range(0, nc, 7):
        sel = cluster == c
        assert len(torch.unique(groups[sel])) == 1 and len(torch.unique(cells[sel], dim=0)) == 1
    values = torch.randn(300, 5, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    pooled = ops.voxel_pool(values, cluster, nc)
    rpooled = ref.voxel_pool(values, cluster, nc)
    assert torch.allclose(pooled, rpooled, atol=1e-12)
    g = torch.randn_like(pooled)
    assert torch.allclose(torch.autograd.grad(pooled, values, g)[0], torch.autograd.grad(rpooled, values, g)[0])
    coarse = torch.randn(nc, 4, dtype=torch.float64, device=device, requires_grad=True)
    dense = ops.voxel_unpool(coarse, cluster)
    assert torch.equal(dense, ref.voxel_unpool(coarse, cluster))
    g = torch.randn_like(dense)
    assert torch.allclose(torch.autograd.grad(dense, coarse, g)[0], torch.autograd.grad(coarse[cluster], coarse, g)[0])
    if device == "cpu":
        small = values[:12].detach().clone().requires_grad_()
        c12, n12 = ops.voxel_clusters(points[:12], 0.3)
        assert torch.autograd.gradcheck(lambda v: ops.voxel_pool(v, c12, n12), (small,))
        cs = torch.randn(n12, 2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda v: ops.voxel_unpool(v, c12), (cs,))


def _aggregate_inputs(device, dtype=torch.float64, n=60, p=80, k=7, cin=5, cmid=4, seed=3):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(p, cin, generator=gen, dtype=dtype)
    w = torch.randn(n, k, cmid, generator=gen, dtype=dtype)
    idx = torch.randint(0, p, (n, k), generator=gen)
    idx[torch.rand(n, k, generator=gen) < 0.2] = -1
    m = torch.rand(n, k, generator=gen, dtype=dtype)
    m[:3] = 0.0  # rows with an all-zero mask hit the eps floor
    m[3:6] = (torch.rand(3, k, generator=gen) < 0.5).to(dtype)
    return [t.to(device) for t in (x, w, idx, m)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("layout", ["channels", "rows"])
# Cmid 8 and 16 take the CUDA "channels" path with 2 and 4 lanes per neighbour (group_sum), 13 one
# thread per (n, k); 13 and 2 leave a partial block of four j in both layouts.
@pytest.mark.parametrize("dtype,cmid", [(torch.float32, 4), (torch.float64, 4), (torch.float32, 13),
                                        (torch.float32, 8), (torch.float64, 16), (torch.float64, 2)])
def test_masked_aggregate_matches_reference(device, layout, dtype, cmid):
    x, w, idx, m = _aggregate_inputs(device, dtype, cmid=cmid)
    xs = [t.clone().requires_grad_() for t in (x, w, m)]
    rs = [t.clone().requires_grad_() for t in (x, w, m)]
    out = ops.masked_pointconv_aggregate(xs[0], xs[1], idx, xs[2], layout=layout)
    rout = ref.masked_pointconv_aggregate(rs[0], rs[1], idx, rs[2])
    assert out.shape == (60, 5 * cmid)
    rel = 1e-4 if dtype == torch.float32 else 1e-10
    assert (out - rout).abs().max() <= rel * (1 + rout.abs().max())
    assert bool((out[:3] == 0).all())
    g = torch.randn_like(out)
    ga = torch.autograd.grad(out, xs, g)
    gr = torch.autograd.grad(rout, rs, g)
    for name, a, b in zip("xwm", ga, gr):
        assert (a - b).abs().max() <= (1e-3 if dtype == torch.float32 else 1e-8) * (1 + b.abs().max()), name


@pytest.mark.parametrize("layout", ["channels", "rows"])
def test_masked_aggregate_ignores_whatever_padding_holds(layout):
    """Padded slots (idx = -1) never reach the sums or the gradients, even holding NaN (the model
    skips NaN checks)."""
    x, w, idx, m = _aggregate_inputs("cpu", torch.float32, k=9)
    idx[:, 2] = -1

    def out_and_grads(w, m):
        leaves = [t.clone().requires_grad_() for t in (x, w, m)]
        out = ops.masked_pointconv_aggregate(leaves[0], leaves[1], idx, leaves[2], layout=layout)
        return [out, *torch.autograd.grad(out, leaves, torch.ones_like(out))]

    clean = out_and_grads(w, m)
    w[:, 2], m[:, 2] = float("nan"), float("inf")
    with trusted_values():
        dirty = out_and_grads(w, m)
    for name, a, b in zip(["out", "grad x", "grad w", "grad m"], clean, dirty):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("layout", ["channels", "rows"])
def test_masked_aggregate_gradcheck_float64(layout):
    x, w, idx, m = _aggregate_inputs("cpu", n=8, p=10, k=4, cin=3, cmid=2)
    m = m + 0.05  # keep the normaliser away from its eps kink
    m[0] = 0.0
    assert torch.autograd.gradcheck(lambda a, b, c: ops.masked_pointconv_aggregate(a, b, idx, c, layout=layout),
                                    tuple(t.requires_grad_() for t in (x, w, m)))


def test_masked_aggregate_layouts_agree_on_a_model_sized_row():
    """The two layouts on the model's shapes (K = 16, Cmid = 4, 3 of 16 padded): the same sums and gradients."""
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(400, 32, generator=gen)
    w, m = torch.randn(300, 16, 4, generator=gen), torch.rand(300, 16, generator=gen)
    idx = torch.randint(0, 400, (300, 16), generator=gen)
    idx[:, 13:] = -1
    results = []
    for layout in ("channels", "rows"):
        leaves = [t.clone().requires_grad_() for t in (x, w, m)]
        out = ops.masked_pointconv_aggregate(leaves[0], leaves[1], idx, leaves[2], layout=layout)
        results.append([out, *torch.autograd.grad(out, leaves, torch.linspace(-1, 1, out.numel()).view_as(out))])
    for name, a, b in zip(["out", "grad x", "grad w", "grad m"], *results):
        assert (a - b).abs().max() <= 1e-5 * (1 + b.abs().max()), name


def test_masked_aggregate_rejects_an_unknown_layout():
    x, w, idx, m = _aggregate_inputs("cpu", torch.float32)
    with pytest.raises(ValueError, match="layout: expected one of"):
        ops.masked_pointconv_aggregate(x, w, idx, m, layout="columns")


def _random_rotation(gen, dtype):
    q = torch.randn(4, generator=gen, dtype=dtype)
    q = q / q.norm()
    w, x, y, z = q
    return torch.stack([torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
                        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
                        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fit_rigid_recovers_rotations_exactly(device, dtype):
    gen = torch.Generator().manual_seed(4)
    num = 6
    seg = torch.randint(0, num, (600,), generator=gen)
    src = torch.randn(600, 3, generator=gen, dtype=dtype) * 0.05
    Rs = torch.stack([_random_rotation(gen, dtype) for _ in range(num)])
    ts = torch.randn(num, 3, generator=gen, dtype=dtype)
    dst = torch.einsum("nij,nj->ni", Rs[seg], src) + ts[seg]
    R, t = ops.fit_rigid(src.to(device), dst.to(device), seg.to(device), num)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(R.cpu(), Rs, atol=tol) and torch.allclose(t.cpu(), ts, atol=tol * 10)
    assert torch.allclose(torch.linalg.det(R.cpu().double()), torch.ones(num, dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_fit_rigid_noisy_matches_svd_reference_and_gradients(device):
    gen = torch.Generator().manual_seed(5)
    seg = torch.randint(0, 4, (200,), generator=gen)
    src = torch.randn(200, 3, generator=gen, dtype=torch.float64)
    R0 = _random_rotation(gen, torch.float64)
    dst = src @ R0.T + 0.2 + 0.05 * torch.randn(200, 3, generator=gen, dtype=torch.float64)
    wts = torch.rand(200, generator=gen, dtype=torch.float64)
    ins = [t.to(device).requires_grad_() for t in (src, dst, wts)]
    rins = [t.clone().detach().requires_grad_() for t in (src, dst, wts)]
    R, t = ops.fit_rigid(ins[0], ins[1], seg.to(device), 4, weights=ins[2])
    Rr, tr = ref.fit_rigid(rins[0], rins[1], seg, 4, weights=rins[2])
    assert torch.allclose(R.cpu(), Rr, atol=1e-10) and torch.allclose(t.cpu(), tr, atol=1e-10)
    gR = torch.randn(4, 3, 3, generator=gen, dtype=torch.float64)
    gt = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    ga = torch.autograd.grad((R * gR.to(device)).sum() + (t * gt.to(device)).sum(), ins)
    gr = torch.autograd.grad((Rr * gR).sum() + (tr * gt).sum(), rins)
    for name, a, b in zip(["src", "dst", "weights"], ga, gr):
        assert (a.cpu() - b).abs().max() <= 1e-3 * (1 + b.abs().max()), name


def test_fit_rigid_gradcheck_float64_and_near_symmetric_spread():
    gen = torch.Generator().manual_seed(6)
    seg = torch.tensor([0] * 6 + [1] * 5)
    src = torch.randn(11, 3, generator=gen, dtype=torch.float64)
    src[6:] = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 0.3]], dtype=torch.float64)
    dst = src @ _random_rotation(gen, torch.float64).T + 0.1 * torch.randn(11, 3, generator=gen, dtype=torch.float64)
    wts = torch.rand(11, generator=gen, dtype=torch.float64) + 0.5
    def fn(a, b, c):
        return torch.cat([x.reshape(-1) for x in ops.fit_rigid(a, b, seg, 2, weights=c)])
    assert torch.autograd.gradcheck(fn, tuple(t.requires_grad_() for t in (src, dst, wts)))


def test_fit_rigid_fallbacks():
    src = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0.5, 0.5, 0.5]])
    dst = src + torch.tensor([0.5, 0.0, 0.0])
    seg = torch.tensor([0, 0, 1, 1, 1, 3])
    R, t = ops.fit_rigid(src, dst, seg, 4)
    eye = torch.eye(3).expand(4, 3, 3)
    assert torch.allclose(R, eye)  # < 3 points, collinear, empty, single point
    assert torch.allclose(t[:2], torch.tensor([[0.5, 0, 0]] * 2)) and torch.equal(t[2], torch.zeros(3))
    zero_w = ops.fit_rigid(src, dst, seg, 4, weights=torch.zeros(6))
    assert torch.allclose(zero_w[0], eye) and torch.equal(zero_w[1], torch.zeros(4, 3))


@pytest.mark.parametrize("call,err,match", [
    (lambda: ops.knn(torch.rand(5, 3), 0, 0.1), ValueError, "k: expected an int in 1..32"),
    (lambda: ops.knn(torch.rand(5, 3), 33, 0.1), ValueError, "k: expected an int in 1..32"),
    (lambda: ops.knn(torch.rand(5, 3), 2, 0.1, stages=8), ValueError, "stages: expected None or an int in 1..7"),
    (lambda: ops.knn_stages(torch.rand(5, 3), 0, 0.1), ValueError, "k: expected an int in 1..32"),
    (lambda: ops.knn(torch.rand(5, 3), 2, -1.0), ValueError, "radius: expected a finite number > 0"),
    (lambda: ops.knn(torch.rand(5, 3), 2, float("inf")), ValueError, "radius"),
    (lambda: ops.knn(torch.rand(5, 2), 2, 0.1), ValueError, "points: expected shape"),
    (lambda: ops.knn(torch.zeros(0, 3), 2, 0.1), ValueError, "points: the point set is empty"),
    (lambda: ops.knn(torch.tensor([[float("nan"), 0, 0]]), 2, 0.1), ValueError, "points: contains NaN"),
    (lambda: ops.knn(torch.rand(5, 3), 2, 0.1, offsets=torch.tensor([0, 4])), ValueError, "offsets"),
    (lambda: ops.knn(torch.rand(5, 3), 2, 0.1, query_offsets=torch.tensor([0, 5])), ValueError, "query_offsets"),
    (lambda: ops.knn(torch.rand(5, 3), 2, 0.1, offsets=torch.tensor([0, 5]), queries=torch.rand(2, 3)),
     ValueError, "query_offsets: must give"),
    (lambda: ops.knn(torch.rand(5, 3), 2, 0.1, offsets=torch.cat([torch.zeros((1 << 24) + 1, dtype=torch.int64),
                                                                  torch.tensor([5])])),
     ValueError, "offsets: at most 16777216 scenes"),
    (lambda: ops.radius_neighbors(torch.rand(5, 3, dtype=torch.float16), 0.1), TypeError, "points: expected dtype"),
    (lambda: ops.voxel_clusters(torch.rand(5, 3), 0.0), ValueError, "cell_size"),
    (lambda: ops.voxel_clusters(torch.rand(5, 3) * 1e6, 0.01), ValueError, "points: span cells"),
    (lambda: ops.voxel_clusters(torch.rand(5, 3), 0.1, torch.full((5,), 1 << 15)),
     ValueError, "groups: expected values"),
    (lambda: ops.voxel_pool(torch.rand(5, 2), torch.tensor([0, 1, 2, 3, 9]), 4),
     ValueError, "cluster: values must lie"),
    (lambda: ops.voxel_unpool(torch.rand(3, 2), torch.tensor([0, 3])), ValueError, "cluster: values must lie"),
    (lambda: ops.masked_pointconv_aggregate(torch.rand(4, 3), torch.rand(2, 2, 4), torch.tensor([[0, 4], [1, 1]]),
                                            torch.rand(2, 2)), ValueError, "idx: values must be -1"),
    (lambda: ops.masked_pointconv_aggregate(torch.rand(4, 3), torch.rand(2, 2, 4), torch.tensor([[0, 1], [1, 1]]),
                                            torch.rand(2, 3)), ValueError, "m: expected shape"),
    (lambda: ops.masked_pointconv_aggregate(torch.rand(4, 3), torch.rand(2, 2, 4).double(), torch.zeros(2, 2).long(),
                                            torch.rand(2, 2)), TypeError, "w: expected dtype"),
    (lambda: ops.masked_pointconv_aggregate(torch.rand(4, 3), torch.rand(2, 2, 4), torch.zeros(2, 2, dtype=torch.int32),
                                            torch.rand(2, 2)), TypeError, "idx: expected dtype"),
    (lambda: ops.masked_pointconv_aggregate(torch.full((4, 3), float("nan")), torch.rand(2, 2, 4),
                                            torch.zeros(2, 2).long(), torch.rand(2, 2)), ValueError, "x: contains NaN"),
    (lambda: ops.fit_rigid(torch.rand(5, 3), torch.rand(4, 3), torch.zeros(5).long(), 1),
     ValueError, "dst: expected shape"),
    (lambda: ops.fit_rigid(torch.rand(5, 3), torch.rand(5, 3), torch.zeros(5).long(), 0), ValueError, "num_segments"),
    (lambda: ops.fit_rigid(torch.rand(5, 3), torch.rand(5, 3), torch.full((5,), 2), 2),
     ValueError, "segment_ids: values"),
    (lambda: ops.fit_rigid(torch.rand(5, 3), torch.rand(5, 3), torch.zeros(5).long(), 1, -torch.ones(5)),
     ValueError, "weights: must be >= 0"),
])
def test_bad_inputs_get_clear_errors(call, err, match):
    with pytest.raises(err, match=match):
        call()


@pytest.mark.parametrize("device", DEVICES)
def test_knn_far_from_the_origin(device):
    """Scenes ~3e7 m from the origin (float64) search as they would near it: each is shifted to its
    own first point before the float32 kernels. Where float32 cannot resolve the radius: ValueError."""
    gen = torch.Generator().manual_seed(4)
    near = torch.rand(300, 3, generator=gen, dtype=torch.float64) * 0.1
    far = near + torch.tensor([3e7, -2e7, 1e7], dtype=torch.float64)
    for points in (far, torch.cat([near, far])):
        points = points.to(device)
        idx, d2 = ops.knn(points, 8, 0.03, offsets=None if len(points) == 300 else
                          torch.tensor([0, 300, 600], device=device))
        assert bool((idx[:, 0] == torch.arange(len(points), device=device)).all())  # each point finds itself
        last = idx[-300:]
        _assert_same_neighbour_sets(torch.where(last >= 0, last - (len(points) - 300), -1), d2[-300:], near, near, 8,
                                    0.03)
    queries = (far[::10] + 0.001).to(device)
    idx, d2 = ops.knn(far.to(device), 4, 0.03, queries=queries)
    _assert_same_neighbour_sets(idx, d2, near, near[::10] + 0.001, 4, 0.03)
    idx, row_splits = ops.radius_neighbors(far.to(device), 0.03)
    ridx, rsplits = ref.radius_neighbors(near.to(device), 0.03)
    assert torch.equal(row_splits, rsplits)
    with pytest.raises(ValueError, match=r"points: torch.float32 coordinates 3(\.\d+)?e\+07 m from the origin "
                                         r"are up to \d.\d+ m apart, coarser than radius / KNN_RADIUS_RESOLUTION"):
        ops.knn(far.float().to(device), 8, 0.03)
    spread = torch.tensor([[0.0, 0, 0], [1e6, 0, 0]], dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match=r"points: a scene spans 1e\+06 m from its first point"):
        ops.knn(spread, 2, 0.03)
    assert ops.knn(spread, 2, 1e3)[0].tolist() == [[0, -1], [1, -1]]
