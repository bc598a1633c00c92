"""SWA (paper §3.1): the β rule, interpolation, Galerkin coarse graphs, saliency, labels, and
silhouettes from a click — on a small space-time volume with a moving bright block."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.segment import (
    SWAParams,
    build_pyramid,
    dense_weights,
    galerkin,
    labels,
    level_labels,
    silhouettes,
    voxel_graph,
)


def _volume():
    rng = np.random.default_rng(0)
    vol = np.full((3, 16, 20), 0.3)
    for t in range(3):
        vol[t, 4:12, 3 + 2 * t:10 + 2 * t] = 0.8  # a block moving right
    return vol + rng.normal(scale=0.02, size=vol.shape), vol > 0.55


@pytest.fixture(scope="module")
def pyramid():
    vol, truth = _volume()
    return build_pyramid(vol, keep_graphs=True), vol, truth


def _dense_P(level):
    """The level's kernel rows (padded) as a dense matrix; the host copy must equal it."""
    cols, vals = np.asarray(level.interpolation.cols), np.asarray(level.interpolation.vals)
    P = np.zeros((cols.shape[0], level.graph.n_nodes))
    np.add.at(P, (np.repeat(np.arange(P.shape[0]), cols.shape[1]), cols.reshape(-1)),
              vals.reshape(-1))
    assert np.array_equal(level.P.toarray(), P)
    return P


def test_finest_graph():
    vol, _ = _volume()
    g = voxel_graph(vol, 10.0)
    W = dense_weights(g)
    assert np.allclose(W, W.T)
    # 6-connectivity: interior voxels have 6 neighbours, corners 3
    deg = (W > 0).sum(1).reshape(vol.shape)
    assert deg[1, 5, 5] == 6 and deg[0, 0, 0] == 3
    i, j = 5 * 20 + 5, 5 * 20 + 6  # (t=0, y=5, x=5) and x + 1
    assert W[i, j] == pytest.approx(np.exp(-10 * abs(vol[0, 5, 5] - vol[0, 5, 6])))


def test_beta_rule_and_interpolation_rows(pyramid):
    pyr, _, _ = pyramid
    beta = SWAParams().beta
    assert pyr.n_levels >= 3
    for lv in pyr.levels:
        g = lv.coarsened
        W = dense_weights(g)
        np.fill_diagonal(W, 0.0)
        seeds = np.asarray(lv.interpolation.seeds)
        valid = np.asarray(g.valid)
        strength = W.sum(1)
        to_c = W[:, seeds].sum(1)
        others = valid & ~seeds
        assert np.all(to_c[others] >= beta * strength[others] - 1e-9)
        rows = _dense_P(lv).sum(1)
        assert np.allclose(rows[valid], 1.0) and np.allclose(rows[~valid], 0.0)
        assert np.all(lv.P.data > 0)


@pytest.mark.parametrize("method", ["scipy", "table"])
def test_galerkin_is_PtWP_and_a_laplacian(pyramid, method):
    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    P = _dense_P(lv)
    W = dense_weights(lv.coarsened, plain=True)
    exact, cut = galerkin(lv.coarsened, lv.interpolation, lv.graph.n_nodes,
                          alpha_intensity=0.0, drop=0.0, method=method)
    Wc = dense_weights(exact, plain=True)
    assert np.allclose(Wc, P.T @ W @ P, atol=1e-10)
    assert np.allclose(np.asarray(cut), np.asarray(exact.degree()))
    L = np.diag(W.sum(1)) - W
    Lc = P.T @ L @ P
    assert np.allclose(Lc, Lc.T) and np.allclose(Lc.sum(1), 0.0, atol=1e-9)
    assert np.linalg.eigvalsh(Lc).min() > -1e-9  # positive semi-definite
    # the coarse volumes are the fine ones through P
    assert np.allclose(np.asarray(lv.graph.volume), P.T @ np.ones(P.shape[0]))


@pytest.mark.parametrize("level", [0, 1])
def test_galerkin_in_chunks_a_grown_table_and_scipy_are_the_same_product(pyramid, level):
    # many chunks of a few terms, a table of half the coarse pairs at first (too small:
    # doubled until it fits; each size compiles once, so not smaller); and scipy's product
    pyr, _, _ = pyramid
    lv = pyr.levels[level]
    args = (lv.coarsened, lv.interpolation, lv.graph.n_nodes)
    whole, cut = galerkin(*args, alpha_intensity=0.0, drop=0.0, method="table")
    pairs = np.count_nonzero(np.asarray(whole.plain)) // 2
    parts, cut2 = galerkin(*args, alpha_intensity=0.0, drop=0.0, chunk=64,
                           table=max(int(pairs) // 2, 8), method="table")
    host, cut3 = galerkin(*args, alpha_intensity=0.0, drop=0.0, method="scipy")
    for other, other_cut in ((parts, cut2), (host, cut3)):
        assert np.allclose(dense_weights(other, plain=True), dense_weights(whole, plain=True),
                           atol=1e-12)
        assert np.allclose(np.asarray(other_cut), np.asarray(cut), atol=1e-12)
        assert np.allclose(np.asarray(other.features), np.asarray(whole.features))
        assert np.allclose(np.asarray(other.volume), np.asarray(whole.volume))


def test_scipys_galerkin_in_row_blocks_gives_the_same_bits(pyramid, monkeypatch):
    # each row of a sparse product is summed alone, so the blocks (and threads) do not
    # change a bit of the coarse graph
    from octojax.segment import coarsen, host

    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    args = (lv.coarsened, lv.interpolation, lv.graph.n_nodes)
    whole, cut = galerkin(*args, method="scipy")
    monkeypatch.setattr(host, "BLOCK", 100)
    monkeypatch.setattr(coarsen, "host_threads", lambda n: 3)
    blocks, cut2 = galerkin(*args, method="scipy")
    for a, b in ((blocks.plain, whole.plain), (blocks.src, whole.src), (cut2, cut),
                 (blocks.internal, whole.internal), (blocks.weight, whole.weight)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_scipys_float32_galerkin_is_the_exact_product_rounded_once():
    # summed in float64, a float32 graph's coarse couplings are the exact Pᵀ W P rounded
    # to float32 once: no summation order shows in them
    from octojax.segment import coarsen

    g = voxel_graph(np.random.default_rng(3).uniform(size=(3, 12, 12)).astype(np.float32))
    seeds = coarsen.select_seeds(g)
    n, m = coarsen.seed_counts(g, seeds)
    P = coarsen.interpolation(g, seeds, m)
    assert P.vals.dtype == np.float32
    n_coarse = coarsen.bucket(n, 1 << 10)
    Pd = np.zeros((g.n_nodes, n_coarse))
    np.add.at(Pd, (np.repeat(np.arange(g.n_nodes), m), np.asarray(P.cols).reshape(-1)),
              np.asarray(P.vals, np.float64).reshape(-1))
    exact = (Pd.T @ dense_weights(g, plain=True) @ Pd).astype(np.float32)
    coarse, _ = galerkin(g, P, n_coarse, alpha_intensity=0.0, drop=0.0, method="scipy")
    got = dense_weights(coarse, plain=True).astype(np.float32)
    assert np.array_equal(got, exact)


def test_galerkin_on_a_cpu_is_scipys(pyramid, monkeypatch):
    from octojax.segment import coarsen

    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    called = []
    scipy_sums = coarsen.scipy_sums
    monkeypatch.setattr(coarsen, "scipy_sums", lambda *a: called.append(1) or scipy_sums(*a))
    galerkin(lv.coarsened, lv.interpolation, lv.graph.n_nodes)
    assert called
    with pytest.raises(InputError, match="method"):
        galerkin(lv.coarsened, lv.interpolation, lv.graph.n_nodes, method="dense")
    with pytest.raises(InputError, match="galerkin"):
        SWAParams(galerkin="dense")


@pytest.mark.parametrize("field, value", [
    ("alpha", -10.0), ("alpha", 0.0), ("beta", -0.2), ("beta", 1.0), ("alpha_intensity", -1.0),
    ("alpha_std", -1.0), ("std_from", 0), ("std_from", 1.5), ("drop", 2.0), ("drop", -0.1),
    ("min_shrink", 0.0), ("min_shrink", 1.5), ("max_levels", 0), ("max_levels", 3.0)])
def test_bad_params_name_the_field(field, value):
    SWAParams()  # the defaults are valid
    with pytest.raises(InputError, match=f"`{field}` must be"):
        SWAParams(**{field: value})


def test_rounds_in_stages_give_the_same_bits(monkeypatch):
    # large graphs run the seed rounds and the Galerkin inserts in stages, over the entries
    # still to do gathered into shorter arrays; forced into stages here (fresh compilations,
    # the cached ones untouched), every seed and every summed coupling is the same to the bit
    import jax

    from octojax.segment import coarsen

    # (a noise volume: its seed rounds go on long enough to reach every stage)
    g = voxel_graph(np.random.default_rng(1).uniform(size=(4, 24, 24)), 10.0)
    seeds = coarsen.select_seeds(g)
    n, m = coarsen.seed_counts(g, seeds)
    P = coarsen.interpolation(g, seeds, m)
    args = (g, P, coarsen.bucket(n, 1 << 10))
    whole, cut = galerkin(*args, chunk=256, method="table")
    monkeypatch.setattr(coarsen, "_STAGED", 16)
    # new functions: JAX keeps its traces per function, so a new jit of the old would not
    # trace again
    seeds_fn, table_fn = coarsen.select_seeds.__wrapped__, coarsen._galerkin_table.__wrapped__

    def table(graph, P, n_coarse, n_chunks, chunk, size):
        return table_fn(graph, P, n_coarse, n_chunks, chunk, size)

    monkeypatch.setattr(coarsen, "_galerkin_table",
                        jax.jit(table, static_argnames=("n_coarse", "chunk", "size")))
    assert np.array_equal(np.asarray(jax.jit(lambda g: seeds_fn(g))(g)), np.asarray(seeds))
    staged, cut2 = galerkin(*args, chunk=256, method="table")
    for a, b in ((staged.plain, whole.plain), (staged.src, whole.src), (cut2, cut),
                 (staged.internal, whole.internal)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_dropped_couplings_stay_in_the_cut(pyramid):
    # a coarse graph with its weak couplings dropped keeps them per aggregate in `dropped`:
    # kept + dropped is the exact product's degree, the cut is unchanged, and the next level
    # carries them up through P
    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    args = (lv.coarsened, lv.interpolation, lv.graph.n_nodes)
    exact, cut = galerkin(*args, alpha_intensity=0.0, drop=0.0)
    sparse, cut_sparse = galerkin(*args, alpha_intensity=0.0, drop=0.5)
    assert np.count_nonzero(sparse.plain) < np.count_nonzero(exact.plain)
    assert np.allclose(np.asarray(sparse.degree() + sparse.dropped), np.asarray(exact.degree()))
    assert np.allclose(np.asarray(cut_sparse), np.asarray(cut))
    up = pyr.levels[1]
    P1 = _dense_P(up)
    carried = P1.T @ np.asarray(sparse.dropped)
    above, cut_up = galerkin(sparse, up.interpolation, up.graph.n_nodes,
                             alpha_intensity=0.0, drop=0.0)
    alone = eqx.tree_at(lambda g: g.dropped, sparse, jnp.zeros_like(sparse.dropped))
    _, cut_alone = galerkin(alone, up.interpolation, up.graph.n_nodes,
                            alpha_intensity=0.0, drop=0.0)
    assert np.allclose(np.asarray(above.dropped), carried)
    assert np.allclose(np.asarray(cut_up), np.asarray(cut_alone) + carried)


def test_coarse_couplings_are_reweighted_by_each_feature(pyramid):
    from octojax.segment.coarsen import _contrasts

    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    args = (lv.coarsened, lv.interpolation, lv.graph.n_nodes)
    alphas = np.array([3.0, 5.0])
    g, _ = galerkin(*args, alpha_intensity=alphas[0], alpha_std=alphas[1])
    f = np.asarray(g.features)
    std = np.sqrt(np.maximum(f[:, 1] - f[:, 0] ** 2, 0.0))
    q = np.stack([f[:, 0], std], axis=1)
    assert np.allclose(np.asarray(_contrasts(g.features)), q)
    src, dst = np.asarray(g.src), np.asarray(g.dst)
    expect = np.asarray(g.plain) * np.exp(-np.abs(q[src] - q[dst]) @ alphas)
    assert np.allclose(np.asarray(g.weight), expect)
    assert np.ptp(std[np.asarray(g.valid)]) > 0


@pytest.mark.parametrize("method", ["scipy", "table"])
def test_a_level_too_large_to_index_names_window_and_scale(pyramid, monkeypatch, method):
    from octojax.segment import coarsen

    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    monkeypatch.setattr(coarsen, "_INDEXED", 16)  # as if int32 indexed 16 entries
    with pytest.raises(InputError, match="window.*scale"):
        galerkin(lv.coarsened, lv.interpolation, lv.graph.n_nodes, method=method)


def test_saliency_matches_the_finest_graph(pyramid):
    pyr, _, _ = pyramid
    lv = pyr.levels[0]
    P = _dense_P(lv)
    W = dense_weights(lv.coarsened)
    gamma = lv.gamma
    for K in (0, 7, lv.n // 2, lv.n - 1):
        u = P[:, K]
        direct = u @ W @ (1 - u) / (0.5 * u @ W @ u)
        assert gamma[K] == pytest.approx(direct, rel=1e-9)
    # for 0/1 memberships the soft cut is uᵀ L u
    u = (np.arange(W.shape[0]) < 40).astype(float)
    L = np.diag(W.sum(1)) - W
    assert u @ W @ (1 - u) == pytest.approx(u @ L @ u)


def test_labels_and_clicked_silhouette(pyramid):
    pyr, vol, truth = pyramid
    assert np.array_equal(labels(pyr, 0).reshape(-1), np.arange(vol.size))
    counts = [len(np.unique(labels(pyr, s))) for s in range(pyr.n_levels + 1)]
    assert all(a >= b for a, b in zip(counts, counts[1:], strict=False))
    # one click inside the block, at some level, gives the moving block in every frame
    best = max(((silhouettes(pyr, s, [[6, 8, 0]]) & truth).sum()
                / (silhouettes(pyr, s, [[6, 8, 0]]) | truth).sum())
               for s in range(pyr.n_levels + 1))
    assert best > 0.95
    with pytest.raises(InputError, match="outside"):
        silhouettes(pyr, 1, [[30, 1, 0]])
    for level in (pyr.n_levels + 1, -1, 1.5):
        with pytest.raises(InputError, match="level"):
            labels(pyr, level)


def test_the_level_choices_check_the_clicks(pyramid):
    from octojax.segment import auto_level, propose_level

    pyr, _, truth = pyramid
    T, H, W = pyr.shape
    for clicks, match in (([[W, 1, 0]], "outside"), ([[1, 1, T]], "outside"),
                          ([[-1, 1, 0]], "outside"), (np.zeros((0, 3)), "empty"),
                          ([[np.nan, 1, 0]], "NaN")):
        with pytest.raises(InputError, match=match):
            auto_level(pyr, clicks)
        with pytest.raises(InputError, match=match):
            propose_level(pyr, truth, clicks)
    with pytest.raises(InputError, match="nothing moves"):
        propose_level(pyr, np.zeros(pyr.shape, bool), [[6, 8, 0]])


def test_the_pyramid_wants_float_intensities_in_0_1(pyramid):
    _, vol, _ = pyramid
    for bad, match in (((vol * 255).astype(np.uint8), "float"), (vol * 255, r"\[0, 1\]"),
                       (np.where(np.arange(vol.size).reshape(vol.shape) == 3, np.nan, vol),
                        "NaN")):
        with pytest.raises(InputError, match=match):
            build_pyramid(bad)


def test_labels_are_the_sharpened_top_down_products_of_P(pyramid):
    """Level s's labels: the argmax of the top-down memberships P1 sharpen(P2 sharpen(…
    sharpen(Ps))) (§3.1, d1 = 0.15), computed here densely."""
    pyr, vol, _ = pyramid
    d1 = 0.15

    def sharpen(M):  # row by row; empty (padding) rows stay empty
        top = M.max(1, keepdims=True)
        keep = (M >= d1) | ((M == top) & (top > 0))
        M = np.where(keep, np.where(M > 1 - d1, 1.0, M), 0.0)
        return M / np.maximum(M.sum(1, keepdims=True), 1e-300)

    Ps = [_dense_P(lv) for lv in pyr.levels]
    walked = list(level_labels(pyr))
    assert len(walked) == pyr.n_levels
    some = [0, 41, 500, vol.size - 1]
    for s, lab in enumerate(walked, 1):
        M = np.eye(Ps[s - 1].shape[1])  # level s's aggregates
        for P in Ps[1:s][::-1]:  # P_s, …, P_2: the memberships of level 1's nodes
            M = sharpen(P @ M)
        U = sharpen(Ps[0][:vol.size] @ M)
        assert np.allclose(U.sum(1), 1)
        sure = np.ptp(np.sort(U, 1)[:, -2:], axis=1) > 1e-9  # no tie for the strongest
        assert np.array_equal(lab[sure], np.argmax(U, 1)[sure])
        assert np.array_equal(labels(pyr, s).reshape(-1), lab)
        # for those few voxels alone (only the nodes they reach): the same labels
        assert np.array_equal(list(level_labels(pyr, some))[s - 1], lab[some])
    assert np.mean(U.max(1) == 1) > 0.5  # at the top, most memberships are a single 1


def test_isolated_voxels_become_seeds():
    vol = (np.indices((1, 4, 4)).sum(0) % 2).astype(float)  # a checkerboard in x, y and t:
    # every neighbour differs, couplings exp(−1000) ≈ 0
    g = voxel_graph(jnp.asarray(vol), 1000.0)
    from octojax.segment import select_seeds

    seeds = np.asarray(select_seeds(g))
    assert seeds.all()


def test_auto_level_picks_the_moving_block(pyramid):
    from octojax.segment import auto_level

    pyr, vol, truth = pyramid
    level = auto_level(pyr, [[6, 8, 0]])
    sil = silhouettes(pyr, level, [[6, 8, 0]])
    assert (sil & truth).sum() / (sil | truth).sum() > 0.9


def test_auto_level_never_takes_the_background(pyramid):
    # a segment holding more than max_share of the volume is never chosen
    from octojax.segment import auto_level

    pyr, vol, _ = pyramid
    click = [[6, 8, 0]]
    for share in (0.5, 0.1):
        sil = silhouettes(pyr, auto_level(pyr, click, max_share=share), click)
        assert sil.mean() <= share


def test_dropping_does_not_hang_on_rounding():
    # on a flat volume every voxel coupling is exactly 1, and many coarse couplings sit
    # exactly at the drop threshold: a rescale by a few float32 ulps must keep the same ones
    from octojax.segment import interpolation, select_seeds
    from octojax.segment.coarsen import bucket, seed_counts

    g = voxel_graph(np.full((3, 16, 20), 0.5, np.float32))
    seeds = select_seeds(g)
    nc, capacity = seed_counts(g, seeds)
    P = interpolation(g, seeds, bucket(capacity, 8))
    kept = []
    for factor in (1.0, 1 + 2e-7, 1 - 2e-7, 1 + 6e-7):
        scaled = eqx.tree_at(lambda x: x.plain, g, g.plain * np.float32(factor))
        coarse, _ = galerkin(scaled, P, bucket(nc, 1 << 10), drop=0.05)
        kept.append(np.count_nonzero(np.asarray(coarse.plain)))
    assert len(set(kept)) == 1


def test_fine_node_padding_changes_only_the_padding(monkeypatch):
    """Large levels pad their node counts in fine buckets (forced here for every level): the
    padded sizes are no longer all powers of two; the real aggregates, their Γ and P agree
    to rounding (the Galerkin table's size follows the padded count — here level 1's table
    is smaller, so its sums run in another order) and the labels of every level are the
    same."""
    from octojax.segment import pyramid as pyramid_module

    vol = np.random.default_rng(2).uniform(size=(2, 40, 40))  # 1288 aggregates at level 1
    coarse = build_pyramid(vol)
    monkeypatch.setattr(pyramid_module, "_FINE_NODES", 0)
    fine = build_pyramid(vol)
    assert fine.n_levels == coarse.n_levels
    assert any(lv.P.shape[1] & (lv.P.shape[1] - 1) for lv in fine.levels)  # not powers of 2
    rows = vol.size
    for a, b in zip(coarse.levels, fine.levels, strict=True):
        assert a.n == b.n
        np.testing.assert_allclose(b.gamma[:b.n], a.gamma[:a.n], rtol=1e-12)
        assert np.all(np.isinf(b.gamma[b.n:]))
        real_a, real_b = a.P[:rows, :a.n], b.P[:rows, :b.n]
        assert real_a.nnz == a.P.nnz == b.P.nnz == real_b.nnz
        dense_a, dense_b = real_a.toarray(), real_b.toarray()  # (a row's order may differ)
        assert np.array_equal(dense_a > 0, dense_b > 0)
        np.testing.assert_allclose(dense_b, dense_a, rtol=1e-12)
        rows = a.n
    for s in range(1, coarse.n_levels + 1):
        assert np.array_equal(labels(coarse, s), labels(fine, s))


def test_labels_in_row_blocks_are_the_same(pyramid, monkeypatch):
    """Long levels' products and sharpenings run in blocks of rows on threads: the same bits
    as in one piece, at every level."""
    from concurrent.futures import ThreadPoolExecutor

    import octojax.segment.pyramid as swa
    from octojax.segment import host

    pyr, _, _ = pyramid
    whole = [labels(pyr, s).reshape(-1) for s in range(1, pyr.n_levels + 1)]
    monkeypatch.setattr(host, "BLOCK", 100)  # every level's P has ≥ 960 rows
    with ThreadPoolExecutor(2) as pool:
        for s, lab in enumerate(whole, 1):
            for threads in (2, 3):
                assert np.array_equal(swa._top_down(pyr, s, None, swa.SHARPEN, pool, threads),
                                      lab)


def test_sharpening_keeps_rows_strongest_and_empty_rows_empty():
    from scipy import sparse

    from octojax.segment.pyramid import SHARPEN, _sharpened, _strongest

    rng = np.random.default_rng(3)
    M = sparse.random_array((1000, 300), density=0.01, rng=rng, format="csr")
    M = sparse.csr_array(M.multiply(1 / np.maximum(M.sum(axis=1), 1e-30)[:, None]))
    M.data[:50] = M.data[50:100]  # some ties
    S = _sharpened(M, SHARPEN)
    empty = np.diff(M.indptr) == 0
    assert empty.any() and np.array_equal(np.diff(S.indptr) == 0, empty)
    assert np.allclose(S.sum(axis=1)[~empty], 1)
    full = np.nonzero(~empty)[0]
    assert np.array_equal(_strongest(S[full]), _strongest(M[full]))


def test_segment_statistics_moments_and_boxes(pyramid):
    """:func:`segments`: each segment's statistics over its voxels, direct here; the moving
    block's segment moves at the block's velocity; every segment's voxels are in its box."""
    from octojax.segment import auto_level, segments

    pyr, vol, truth = pyramid
    level = auto_level(pyr, [[6, 8, 0]])
    seg = segments(pyr, level)
    assert np.array_equal(seg.labels, labels(pyr, level))
    assert seg.volume.sum() == pytest.approx(vol.size, rel=1e-5)
    assert seg.size.sum() == vol.size
    K = seg.labels[0, 8, 6]
    # the block moves 2 px per frame to the right; its segment is the block (IoU > 0.9)
    assert seg.velocity[K] == pytest.approx([2.0, 0.0], abs=0.3)
    assert seg.intensity[K] == pytest.approx(0.8, abs=0.05)
    bt, by, bx = np.nonzero(truth)
    assert seg.centroid[K] == pytest.approx([bx.mean(), by.mean(), bt.mean()], abs=0.5)
    for k in range(len(seg.box)):
        tt, yy, xx = np.nonzero(seg.labels == k)
        if not len(tt):
            assert seg.box[k].tolist() == [-1] * 6 and np.isnan(seg.intensity[k])
            continue
        assert seg.box[k].tolist() == [xx.min(), yy.min(), tt.min(), xx.max() + 1,
                                       yy.max() + 1, tt.max() + 1]
        assert seg.size[k] == len(tt)
        values = vol[tt, yy, xx]
        assert seg.intensity[k] == pytest.approx(values.mean())
        assert seg.intensity_std[k] == pytest.approx(values.std(), abs=1e-9)
        assert seg.centroid[k] == pytest.approx([xx.mean(), yy.mean(), tt.mean()])
        assert seg.spread[k] == pytest.approx([xx.std(), yy.std(), tt.std()], abs=1e-9)
        if np.ptp(tt):
            assert seg.velocity[k] == pytest.approx(
                [np.polyfit(tt, xx, 1)[0], np.polyfit(tt, yy, 1)[0]], abs=1e-9)
        else:
            assert np.isnan(seg.velocity[k]).all()
    with pytest.raises(InputError, match="level"):
        segments(pyr, 0)
