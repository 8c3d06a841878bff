"""The numba kernel of `normals._agglomerate` against the pure-Python greedy merge it replaced."""
import heapq

import numpy as np
import pytest

from reconstruction.orientation import _MIN_VOTE, _VOTE_SHARE, _agglomerate, _resolve


def reference_agglomerate(m, a, b, vote, count):
    """The pure-Python implementation `_agglomerate` had before the numba kernel (kept verbatim)."""
    adj: list[dict] = [dict() for _ in range(m)]
    heap = []
    for x, y, v, c in zip(a.tolist(), b.tolist(), vote.tolist(), count.tolist()):
        e = [v, c]
        adj[x][y] = e
        adj[y][x] = e
        heap.append((-abs(v), x, y))
    heapq.heapify(heap)
    parent = np.arange(m)
    rel = np.ones(m)
    while heap:
        key, x, y = heapq.heappop(heap)
        e = adj[x].get(y)
        if e is None or -key != abs(e[0]):
            continue  # merged away or updated since it was pushed
        if abs(e[0]) < max(_MIN_VOTE, _VOTE_SHARE * e[1]):
            continue
        if len(adj[x]) < len(adj[y]):
            x, y = y, x
        f = 1.0 if e[0] >= 0 else -1.0
        parent[y] = x
        rel[y] = f
        del adj[x][y]
        for z, ez in adj[y].items():
            if z == x:
                continue
            del adj[z][y]
            ex = adj[x].get(z)
            if ex is None:
                ex = [f * ez[0], ez[1]]
                adj[x][z] = ex
                adj[z][x] = ex
            else:
                ex[0] += f * ez[0]
                ex[1] += ez[1]
            heapq.heappush(heap, (-abs(ex[0]), x, z))
        adj[y] = {}
    sign, root = _resolve(parent, rel)
    return sign, root


def random_links(rng, m, n_links, ties):
    """Distinct unordered pairs (either order), votes of both signs, counts >= 1; `ties`: small integer votes."""
    n_links = min(n_links, m * (m - 1) // 2)
    pairs = set()
    while len(pairs) < n_links:
        x, y = (int(t) for t in rng.integers(0, m, 2))
        if x != y and (min(x, y), max(x, y)) not in pairs:
            pairs.add((min(x, y), max(x, y)))
    pairs = sorted(pairs)
    rng.shuffle(pairs)
    a = np.array([p[0] for p in pairs], dtype=np.int64).reshape(-1)
    b = np.array([p[1] for p in pairs], dtype=np.int64).reshape(-1)
    swap = rng.random(a.size) < 0.3  # the caller gives a < b; the merge must not rely on it
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    count = rng.integers(1, 40, a.size).astype(np.float64)
    if ties:
        vote = rng.integers(-12, 13, a.size).astype(np.float64)
    else:
        vote = rng.normal(0.3, 1.0, a.size) * count
    return a, b, vote, count


def assert_same(m, a, b, vote, count):
    sign, group = _agglomerate(m, a, b, vote, count)
    ref_sign, ref_group = reference_agglomerate(m, a, b, vote, count)
    assert sign.shape == (m,) and group.shape == (m,)
    assert np.all(np.abs(sign) == 1.0)
    # the same partition: a one-to-one map between the group labels
    pairs = np.unique(np.stack([group, ref_group]), axis=1)
    assert np.unique(pairs[0]).size == pairs.shape[1] == np.unique(pairs[1]).size
    # the same signs up to one flip per group
    _, first = np.unique(group, return_index=True)
    flip = np.zeros(m)
    flip[group[first]] = sign[first] * ref_sign[first]
    np.testing.assert_array_equal(sign * flip[group], ref_sign)
    # in fact identical: the kernel pops in the reference's tuple order and sums in its order
    np.testing.assert_array_equal(sign, ref_sign)
    np.testing.assert_array_equal(group, ref_group)
    return group


@pytest.mark.parametrize("seed", range(12))
def test_matches_reference_on_random_links(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(2, 400))
    n_links = int(rng.integers(0, 4 * m))
    a, b, vote, count = random_links(rng, m, n_links, ties=seed % 2 == 0)
    assert_same(m, a, b, vote, count)


def test_matches_reference_with_many_ties():
    rng = np.random.default_rng(99)
    m = 300
    a, b, vote, count = random_links(rng, m, 1200, ties=True)
    vote = np.sign(vote) * 6.0  # every |vote| equal: the order is set by the patch ids alone
    count = np.full(a.size, 8.0)
    group = assert_same(m, a, b, vote, count)
    assert np.unique(group).size < m


def test_matches_reference_on_a_grid():
    rng = np.random.default_rng(5)
    a, b, vote, count = grid_links(rng, 12)
    group = assert_same(12 ** 3, a, b, vote, count)
    assert np.unique(group).size < 12 ** 3 // 2


def test_matches_reference_on_a_complete_graph():
    rng = np.random.default_rng(3)
    m = 80
    a, b, vote, count = random_links(rng, m, m * (m - 1) // 2, ties=False)
    vote = np.where(rng.random(a.size) < 0.8, np.abs(vote) + 5.0, vote)  # mostly agreeing: long merge chains
    assert_same(m, a, b, vote, count)


def test_single_patch_no_links():
    empty_i = np.empty(0, np.int64)
    empty_f = np.empty(0, np.float64)
    sign, group = _agglomerate(1, empty_i, empty_i, empty_f, empty_f)
    np.testing.assert_array_equal(sign, [1.0])
    np.testing.assert_array_equal(group, [0])


def test_no_link_strong_enough():
    a = np.array([0, 1], np.int64)
    b = np.array([1, 2], np.int64)
    vote = np.array([3.9, -30.0])
    count = np.array([4.0, 121.0])  # 30 < 0.25 x 121
    sign, group = _agglomerate(3, a, b, vote, count)
    np.testing.assert_array_equal(sign, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(group, [0, 1, 2])


def test_negative_vote_flips():
    a = np.array([0, 1], np.int64)
    b = np.array([1, 2], np.int64)
    vote = np.array([-10.0, 8.0])
    count = np.array([10.0, 10.0])
    sign, group = _agglomerate(3, a, b, vote, count)
    assert np.unique(group).size == 1
    assert sign[0] == -sign[1] and sign[1] == sign[2]


def grid_links(rng, side):
    """Patches on a side^3 grid linked to their 6 neighbours; arbitrary patch signs, votes mostly strong."""
    idx = np.arange(side ** 3).reshape(side, side, side)
    a = np.concatenate([idx[:-1].ravel(), idx[:, :-1].ravel(), idx[:, :, :-1].ravel()]).astype(np.int64)
    b = np.concatenate([idx[1:].ravel(), idx[:, 1:].ravel(), idx[:, :, 1:].ravel()]).astype(np.int64)
    s = rng.choice([-1.0, 1.0], side ** 3)
    count = (rng.poisson(12, a.size) + 1).astype(np.float64)
    vote = s[a] * s[b] * count * rng.uniform(0.5, 1.0, a.size) + rng.normal(0, 2, a.size) * np.sqrt(count)
    noisy = rng.random(a.size) < 0.05
    vote[noisy] = rng.normal(0, 1, noisy.sum()) * count[noisy]
    return a, b, vote, count
