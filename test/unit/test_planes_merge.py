"""Online EM internals: pair sums, merge groups checked as a whole (kerb chains)."""

import numpy as np

from lidar_registration.planes import OnlinePlanarMap, PlanarMapConfig, _fit_scatter, _pair_sums


def test_pair_sums_equal_the_dense_weighted_sums():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3)) * 10
    ii = rng.integers(0, 50, 200)
    kk = rng.integers(0, 4, 200)
    r = rng.uniform(0, 1, 200)
    W, S1, S2 = _pair_sums(ii, kk, r, P, 5)
    R = np.zeros((50, 5))
    np.add.at(R, (ii, kk), r)
    assert np.allclose(W, R.sum(axis=0))
    assert np.allclose(S1, R.T @ P)
    assert np.allclose(S2, np.einsum("nk,na,nb->kab", R, P, P))
    assert W[4] == 0 and np.all(S2[4] == 0)


def _patch(rng, x0, x1, y0, y1, z, n, noise=0.02):
    return np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), z + rng.normal(0, noise, n)]


def _map_with(patches) -> OnlinePlanarMap:
    m = OnlinePlanarMap(PlanarMapConfig())
    m._append_planes(len(patches))
    for k, Q in enumerate(patches):
        W, S1, S2 = float(len(Q)), Q.sum(axis=0), Q.T @ Q
        m._tW[k], m._tS1[k], m._tS2[k] = W, S1, S2
        _, vals, _ = _fit_scatter(np.array([W]), S1[None], S2[None])
        m._rms[k] = np.sqrt(vals[0, 0])
    return m


def test_merge_groups_do_not_chain_across_a_kerb():
    """Two coplanar sidewalks (kerb 0.15 m above the road) and a small road piece between
    them: each sidewalk-road pair alone passes the flatness and variance tests (the road
    piece is 2 % of the weight), but the road piece sits a kerb height off the joint plane
    and must stay on its own; the sidewalks join."""
    rng = np.random.default_rng(0)
    left = _patch(rng, 0, 40, 5.5, 14, 0.15, 4000)
    right = _patch(rng, 0, 40, -14, -5.5, 0.15, 4000)
    road = _patch(rng, 18, 22, -5.5, 5.5, 0.0, 90)
    m = _map_with([left, right, road])
    c = m.config
    cand = np.arange(3)
    ii, jj = np.array([0, 2, 0]), np.array([2, 1, 1])
    W = m._tW[ii] + m._tW[jj]
    _, vals, _ = _fit_scatter(W, m._tS1[ii] + m._tS1[jj], m._tS2[ii] + m._tS2[jj])
    pooled = (m._tW[ii] * m._rms[ii] ** 2 + m._tW[jj] * m._rms[jj] ** 2) / W
    pair_ok = (np.sqrt(vals[:, 0]) <= c.merge_max_rms_factor * c.sigma_m) \
        & (vals[:, 0] <= c.merge_max_var_ratio * pooled)
    assert pair_ok.all()            # the pairwise tests alone would chain all three
    lab = m._merge_groups(cand, ii, jj, vals[:, 0])
    assert lab[0] == lab[1]         # the coplanar sidewalks join
    assert lab[2] != lab[0]         # the road piece does not


def test_merge_groups_join_a_coplanar_chain():
    rng = np.random.default_rng(1)
    parts = [_patch(rng, 10 * k, 10 * k + 10, 0, 6, 0.0, 600) for k in range(4)]
    m = _map_with(parts)
    ii, jj = np.array([0, 1, 2]), np.array([1, 2, 3])
    W = m._tW[ii] + m._tW[jj]
    _, vals, _ = _fit_scatter(W, m._tS1[ii] + m._tS1[jj], m._tS2[ii] + m._tS2[jj])
    lab = m._merge_groups(np.arange(4), ii, jj, vals[:, 0])
    assert len(set(lab.tolist())) == 1
