"""Tests of the FAISS-backed neighbour index over augmented states."""
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_hcg.data.neighbour_index import NeighbourIndex
from torchrl_hcg.objectives.bounds import augmented_distance

DS, DG = 6, 3


def _clustered(m, ds=DS, dg=DG, num_blobs=20, spread=0.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(num_blobs, ds + dg, generator=g) * 3
    labels = torch.randint(0, num_blobs, (m,), generator=g)
    x = centres[labels] + spread * torch.randn(m, ds + dg, generator=g)
    return x[:, :ds].contiguous(), x[:, ds:].contiguous()


def _payload(m, seed=1):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "action": torch.randn(m, 4, generator=g),
            "step": torch.arange(m),
            "success": torch.rand(m, generator=g) > 0.5,
            "next": {"observation": torch.randn(m, 2, 5, generator=g)},
        },
        batch_size=[m],
    )


def _check_invalid_slots_zero(td):
    inv = ~td["mask"]
    assert (td["index"][inv] == -1).all()
    assert torch.isinf(td["distance"][inv]).all()
    for key in td.keys(include_nested=True, leaves_only=True):
        if key in ("index", "distance", "mask"):
            continue
        assert not td[key][inv].any(), key


class TestEmptyAndTiny:
    def test_empty_build(self):
        index = NeighbourIndex(num_neighbours=5)
        index.build(torch.zeros(0, DS), torch.zeros(0, DG), _payload(0))
        assert index.is_empty and index.num_points == 0 and index.num_clusters == 0
        assert index.cluster_of_points.shape == (0,)
        td, cluster = index.query(torch.randn(7, DS), torch.randn(7, DG), return_cluster=True)
        assert td.batch_size == (7, 5)
        assert not td["mask"].any()
        assert td["state"].shape == (7, 5, DS) and td["rel_goal"].shape == (7, 5, DG)
        assert td["action"].shape == (7, 5, 4) and td["next", "observation"].shape == (7, 5, 2, 5)
        assert td["success"].dtype == torch.bool
        _check_invalid_slots_zero(td)
        assert (cluster == -1).all()
        assert (index.assign(torch.randn(2, DS), torch.randn(2, DG)) == -1).all()
        assert not index.exact_query(torch.randn(3, DS), torch.randn(3, DG))["mask"].any()

    def test_never_built(self):
        index = NeighbourIndex(num_neighbours=3)
        td = index.query(torch.randn(2, DS), torch.randn(2, DG))
        assert td.batch_size == (2, 3) and not td["mask"].any()

    def test_below_min_points_is_empty(self):
        s, g = _clustered(5)
        index = NeighbourIndex(min_points=10, radius=math.inf)
        index.build(s, g, _payload(5))
        assert index.is_empty and index.num_points == 5
        td = index.query(s, g)
        assert not td["mask"].any()
        _check_invalid_slots_zero(td)

    def test_tiny_fewer_points_than_neighbours_and_clusters(self):
        s, g = _clustered(3)
        index = NeighbourIndex(num_clusters=64, num_neighbours=8, radius=math.inf)
        index.build(s, g, _payload(3))
        assert index.num_clusters == 3 and index.index_type == "flat"
        td = index.query(s, g)
        assert td.batch_size == (3, 8)
        assert td["mask"].sum(-1).tolist() == [3, 3, 3]
        # each point is its own nearest neighbour at distance 0
        assert td["index"][:, 0].tolist() == [0, 1, 2]
        torch.testing.assert_close(td["distance"][:, 0], torch.zeros(3))
        assert (td["index"][:, 3:] == -1).all()
        _check_invalid_slots_zero(td)

    def test_single_point(self):
        index = NeighbourIndex(radius=math.inf)
        index.build(torch.ones(1, DS), torch.ones(1, DG))
        assert index.num_clusters == 1
        td, cluster = index.query(torch.zeros(2, DS), torch.zeros(2, DG), return_cluster=True)
        assert td["mask"].sum().item() == 2 and cluster.tolist() == [0, 0]


class TestQuery:
    @pytest.fixture(scope="class")
    def built(self):
        s, g = _clustered(3000)
        payload = _payload(3000)
        index = NeighbourIndex(state_weight=0.7, num_clusters=16, num_neighbours=8, radius=2.0)
        index.build(s, g, payload)
        gen = torch.Generator().manual_seed(5)
        qs = s[:200] + 0.2 * torch.randn(200, DS, generator=gen)
        qg = g[:200] + 0.2 * torch.randn(200, DG, generator=gen)
        return index, s, g, payload, qs, qg

    def test_within_radius_and_sorted_by_exact_distance(self, built):
        index, s, g, _, qs, qg = built
        td = index.query(qs, qg)
        assert td.batch_size == (200, 8)
        mask = td["mask"]
        assert mask.any(-1).float().mean() > 0.9  # the test is not vacuous
        d = td["distance"]
        assert (d[mask] < index.radius).all()
        # the distance is the exact Eq. 3 distance to the returned neighbour
        recomputed = augmented_distance(qs, qg, s[td["index"].clamp_min(0)], g[td["index"].clamp_min(0)], 0.7)
        torch.testing.assert_close(d[mask], recomputed[mask])
        # sorted ascending, invalid (+inf) slots last
        assert (d[:, 1:] >= d[:, :-1]).all()
        _check_invalid_slots_zero(td)

    def test_matches_exact_when_candidates_cover_all(self):
        s, g = _clustered(30)
        index = NeighbourIndex(num_neighbours=4, candidate_factor=8, radius=3.0)  # 32 candidates >= 30 points
        index.build(s, g)
        qs, qg = s + 0.1, g - 0.1
        a, b = index.query(qs, qg), index.exact_query(qs, qg)
        assert torch.equal(a["index"], b["index"])
        torch.testing.assert_close(a["distance"], b["distance"])

    def test_payload_gathered(self, built):
        index, s, g, payload, qs, qg = built
        td = index.query(qs, qg)
        mask = td["mask"]
        idx = td["index"][mask]
        expected = payload[idx]
        for key in payload.keys(include_nested=True, leaves_only=True):
            assert torch.equal(td[key][mask], expected[key]), key
        assert torch.equal(td["step"][mask], idx)
        assert torch.equal(td["state"][mask], s[idx]) and torch.equal(td["rel_goal"][mask], g[idx])

    def test_exclude(self, built):
        index, s, g, _, _, _ = built
        td = index.query(s[:50], g[:50])
        assert (td["index"][:, 0] == torch.arange(50)).all()
        td = index.query(s[:50], g[:50], exclude=torch.arange(50))
        assert not (td["index"] == torch.arange(50)[:, None]).any()
        td_exact = index.exact_query(s[:50], g[:50], exclude=torch.arange(50))
        assert not (td_exact["index"] == torch.arange(50)[:, None]).any()

    def test_assign_nearest_centroid(self, built):
        index, s, g, _, qs, qg = built
        cluster = index.assign(qs, qg)
        emb = torch.cat([0.7 * qs, qg], dim=-1)
        # the embedding is zero-padded to a multiple of 8 columns; the padding is all zero
        centroids = index.centroids[:, : emb.shape[-1]]
        assert bool((index.centroids[:, emb.shape[-1]:] == 0).all())
        d2 = torch.cdist(emb, centroids, compute_mode="donot_use_mm_for_euclid_dist")
        best = d2.min(-1).values
        chosen = d2.gather(1, cluster[:, None]).squeeze(1)
        torch.testing.assert_close(chosen, best)  # equal up to ties
        assert cluster.dtype == torch.long and cluster.min() >= 0 and cluster.max() < index.num_clusters
        # cluster_of_points is the assignment of the built points
        assert torch.equal(index.cluster_of_points, index.assign(s, g))
        _, c2 = index.query(qs, qg, return_cluster=True)
        assert torch.equal(c2, cluster)

    def test_determinism_under_seed(self):
        s, g = _clustered(5000, seed=3)
        a = NeighbourIndex(num_clusters=32, seed=7)
        b = NeighbourIndex(num_clusters=32, seed=7)
        a.build(s, g)
        b.build(s, g)
        assert torch.equal(a.cluster_of_points, b.cluster_of_points)
        assert torch.equal(a.centroids, b.centroids)
        assert torch.equal(a.query(s[:20], g[:20])["index"], b.query(s[:20], g[:20])["index"])

    def test_bad_inputs(self, built):
        index = built[0]
        with pytest.raises(ValueError, match="Ds=6"):
            index.query(torch.zeros(2, DS + 1), torch.zeros(2, DG))
        with pytest.raises(ValueError, match="rows"):
            index.query(torch.zeros(2, DS), torch.zeros(3, DG))
        fresh = NeighbourIndex()
        with pytest.raises(ValueError, match="payload"):
            fresh.build(torch.zeros(4, DS), torch.zeros(4, DG), _payload(5))
        with pytest.raises(ValueError, match="clash"):
            fresh.build(torch.zeros(4, DS), torch.zeros(4, DG), TensorDict({"mask": torch.zeros(4)}, [4]))
        with pytest.raises(ValueError, match="radius"):
            NeighbourIndex(radius=0.0)
        with pytest.raises(ValueError, match="num_neighbours"):
            NeighbourIndex(num_neighbours=0)


class TestLarge:
    def test_ivf_recall_against_exact(self):
        # 60k clustered 31-d points (28-d state + 3-d goal); IVF forced by flat_max_size.
        # Isotropic blobs are harder for IVF than trajectories: more lists are probed here
        # than the default (the default is measured on trajectory-like data in benchmarks/)
        m, ds, dg = 60_000, 28, 3
        s, g = _clustered(m, ds=ds, dg=dg, num_blobs=50, spread=0.5, seed=11)
        index = NeighbourIndex(num_clusters=64, num_neighbours=8, radius=4.5, flat_max_size=20_000,
                               ivf_nlist=980, ivf_nprobe=32, candidate_factor=8)
        index.build(s, g)
        assert index.index_type == "ivf" and index.num_points == m and index.num_clusters == 64
        assert index.cluster_of_points.shape == (m,)
        gen = torch.Generator().manual_seed(12)
        qi = torch.randint(0, m, (256,), generator=gen)
        qs = s[qi] + 0.1 * torch.randn(256, ds, generator=gen)
        qg = g[qi] + 0.1 * torch.randn(256, dg, generator=gen)
        approx = index.query(qs, qg)
        exact = index.exact_query(qs, qg)
        assert exact["mask"].sum() > 256 * 4  # plenty of true neighbours to recall
        hits = 0
        for i in range(256):
            a = set(approx["index"][i][approx["mask"][i]].tolist())
            b = set(exact["index"][i][exact["mask"][i]].tolist())
            hits += len(a & b)
        recall = hits / exact["mask"].sum().item()
        assert recall >= 0.9, f"recall@8 {recall:.4f}"
        # whatever the IVF returns is valid: within radius and sorted
        d = approx["distance"]
        assert (d[approx["mask"]] < 4.5).all() and (d[:, 1:] >= d[:, :-1]).all()


# ---------------------------------------------------------------------- the search paths (issue 21 item 5)
def _query_before_17dec(index, states, rel_goals, exclude=None):
    """``(index, distance)`` of NeighbourIndex.query as it was before 17 Dec 2026 (verbatim):
    the candidate_factor * n embedded nearest candidates, all reranked by Eq. 3, top n."""
    k_n = index.num_neighbours
    n_cand = min(index.num_points, index.candidate_factor * k_n)
    emb = index._embed(states, rel_goals).numpy()
    _, cand = index._search_index.search(emb, n_cand)
    cand = torch.from_numpy(cand.astype("int64"))
    safe = cand.clamp_min(0)
    dist = augmented_distance(states, rel_goals, index.states[safe], index.rel_goals[safe], index.state_weight)
    invalid = (cand < 0) | ~(dist < index.radius)
    if exclude is not None:
        invalid |= cand == exclude.view(-1, 1)
    dist = dist.masked_fill(invalid, math.inf)
    n_keep = min(k_n, n_cand)
    dist, pos = dist.topk(n_keep, dim=1, largest=False, sorted=True)
    idx = cand.gather(1, pos).masked_fill(torch.isinf(dist), -1)
    if n_keep < k_n:
        idx = torch.cat([idx, idx.new_full((idx.shape[0], k_n - n_keep), -1)], dim=1)
        dist = torch.cat([dist, dist.new_full((dist.shape[0], k_n - n_keep), math.inf)], dim=1)
    return idx, dist


def _dense_ivf(radius=2.0, nprobe=2, search="knn", seed=21):
    """An IVF index over 20k clustered points whose queries range from no point within eps1
    to hundreds (more than the 32 candidates: the 'saturated' rows)."""
    s, g = _clustered(20_000, num_blobs=40, spread=0.6, seed=seed)
    index = NeighbourIndex(num_neighbours=8, radius=radius, flat_max_size=1000, ivf_nprobe=nprobe, search=search)
    index.build(s, g)
    gen = torch.Generator().manual_seed(seed + 1)
    qi = torch.randint(0, 20_000, (600,), generator=gen)
    scale = torch.rand(600, 1, generator=gen) * 1.5  # from on the data to off it
    qs = s[qi] + scale * torch.randn(600, DS, generator=gen)
    qg = g[qi] + scale * torch.randn(600, DG, generator=gen)
    return index, s, g, qs, qg, qi


class TestSearchPaths:
    @pytest.mark.parametrize("nprobe", [1, 2, 8])
    @pytest.mark.parametrize("use_exclude", [False, True])
    def test_ivf_knn_equals_the_previous_implementation_on_both_paths(self, nprobe, use_exclude):
        index, s, g, qs, qg, qi = _dense_ivf(nprobe=nprobe)
        assert index.index_type == "ivf"
        exclude = torch.where(torch.arange(600) % 3 == 0, qi, torch.full_like(qi, -1)) if use_exclude else None
        ref_idx, ref_dist = _query_before_17dec(index, qs, qg, exclude)
        # the range-first path, then the top-k path (chosen by the saturated share of the last query)
        index._saturated_share = 0.0
        first = index.query(qs, qg, exclude=exclude, gather=False)
        share = index._saturated_share
        assert 0.02 < share < 0.9  # both kinds of rows are present: neither path is vacuous
        index._saturated_share = 1.0
        second = index.query(qs, qg, exclude=exclude, gather=False)
        for td in (first, second):
            assert torch.equal(td["index"], ref_idx)
            assert torch.equal(td["distance"], ref_dist)
        assert 0 < int(first["mask"].sum()) < first["mask"].numel()

    def test_ivf_ties_between_duplicate_points_are_broken_as_before(self):
        # every point stored three times (as the capped index draws a transition repeatedly):
        # equal distances, which the selection must order as the top-k search's result did
        s, g = _clustered(6000, num_blobs=40, spread=0.6, seed=31)
        s, g = torch.cat([s, s, s]), torch.cat([g, g, g])
        perm = torch.randperm(18_000, generator=torch.Generator().manual_seed(0))
        index = NeighbourIndex(num_neighbours=8, radius=1.5, flat_max_size=1000)
        index.build(s[perm], g[perm])
        gen = torch.Generator().manual_seed(32)
        qs = s[:500] + 0.3 * torch.randn(500, DS, generator=gen)
        qg = g[:500] + 0.3 * torch.randn(500, DG, generator=gen)
        ref_idx, ref_dist = _query_before_17dec(index, qs, qg)
        assert (ref_dist[:, 1:] == ref_dist[:, :-1]).any()  # ties are there
        for share in (0.0, 1.0):
            index._saturated_share = share
            td = index.query(qs, qg, gather=False)
            assert torch.equal(td["index"], ref_idx) and torch.equal(td["distance"], ref_dist)

    @pytest.mark.parametrize("radius", [0.5, 2.0, math.inf])
    def test_flat_knn_equals_the_previous_implementation(self, radius):
        s, g = _clustered(3000, seed=4)
        index = NeighbourIndex(num_neighbours=8, radius=radius)
        index.build(s, g)
        assert index.index_type == "flat"
        gen = torch.Generator().manual_seed(6)
        qs = s[:300] + torch.rand(300, 1, generator=gen) * torch.randn(300, DS, generator=gen)
        qg = g[:300] + torch.rand(300, 1, generator=gen) * torch.randn(300, DG, generator=gen)
        exclude = torch.arange(300)
        for ex in (None, exclude):
            td = index.query(qs, qg, exclude=ex, gather=False)
            ref_idx, ref_dist = _query_before_17dec(index, qs, qg, ex)
            assert torch.equal(td["index"], ref_idx) and torch.equal(td["distance"], ref_dist)

    def test_too_few_points_for_the_candidates(self):
        s, g = _clustered(5)
        index = NeighbourIndex(num_neighbours=8, candidate_factor=4, radius=3.0)
        index.build(s, g)
        td = index.query(s + 0.1, g)
        ref_idx, ref_dist = _query_before_17dec(index, s + 0.1, g)
        assert torch.equal(td["index"], ref_idx) and torch.equal(td["distance"], ref_dist)

    def test_flat_range_is_exact_search(self):
        s, g = _clustered(3000, seed=8)
        index = NeighbourIndex(num_neighbours=8, radius=2.5, search="range")
        index.build(s, g)
        gen = torch.Generator().manual_seed(9)
        qs = s[:200] + 0.3 * torch.randn(200, DS, generator=gen)
        qg = g[:200] + 0.3 * torch.randn(200, DG, generator=gen)
        for ex in (None, torch.arange(200)):
            td = index.query(qs, qg, exclude=ex)
            exact = index.exact_query(qs, qg, exclude=ex)
            assert td["mask"].sum() > 200 * 6  # many queries have more than n neighbours
            assert torch.equal(td["mask"], exact["mask"])
            torch.testing.assert_close(td["distance"], exact["distance"])
            assert torch.equal(td["index"], exact["index"])  # no ties in continuous data
            _check_invalid_slots_zero(td)

    def test_ivf_range_finds_at_least_what_knn_finds(self):
        index, s, g, qs, qg, _ = _dense_ivf()
        knn = index.query(qs, qg, gather=False)
        index.search = "range"
        rng = index.query(qs, qg, gather=False)
        exact = index.exact_query(qs, qg)
        # range's candidates include knn's: at every rank its distance is no larger
        assert (rng["distance"] <= knn["distance"]).all()
        assert (rng["mask"].sum(-1) >= knn["mask"].sum(-1)).all()
        assert (rng["distance"][rng["mask"]] < index.radius).all()

        def recall(td):
            def found(t, i):
                return set(t["index"][i][t["mask"][i]].tolist())

            return sum(len(found(td, i) & found(exact, i)) for i in range(qs.shape[0])) / int(exact["mask"].sum())

        assert recall(rng) >= recall(knn) and recall(rng) > 0.9

    def test_search_modes_are_checked(self):
        with pytest.raises(ValueError, match="search"):
            NeighbourIndex(search="hnsw")
        with pytest.raises(ValueError, match="finite radius"):
            NeighbourIndex(search="range", radius=math.inf)
        index = NeighbourIndex()
        with pytest.raises(ValueError, match="search"):
            index.search = "exact"
        index.build(*_clustered(50))
        with pytest.raises(ValueError, match="exclude"):
            index.query(torch.zeros(3, DS), torch.zeros(3, DG), exclude=torch.zeros(2, dtype=torch.long))


# ---------------------------------------------------------------------- the range result's order
class TestRangeResultOrder:
    """``_order_by_query_distance_id`` must give ``np.lexsort((ids, d2, qid))`` exactly."""

    def test_hand_computed(self):
        import numpy as np

        from torchrl_hcg.data.neighbour_index import _order_by_query_distance_id

        # query 0: ids 7 (d 0.5), 3 (d 0.25), 9 (d 0.25, from another list: after 3 by id)
        # query 1: ids 4 (d 0.0), 2 (d 1.0)
        qid = np.array([0, 0, 0, 1, 1])
        d2 = np.array([0.5, 0.25, 0.25, 0.0, 1.0], dtype=np.float32)
        ids = np.array([7, 9, 3, 4, 2])
        order = _order_by_query_distance_id(qid, d2, ids)
        assert ids[order].tolist() == [3, 9, 7, 4, 2]
        assert order.tolist() == np.lexsort((ids, d2, qid)).tolist()

    @pytest.mark.parametrize("case", ["random", "duplicates_in_a_list", "ties_across_lists", "negative_zero"])
    def test_equals_lexsort(self, case):
        import numpy as np

        from torchrl_hcg.data.neighbour_index import _order_by_query_distance_id

        rng = np.random.default_rng(0)
        b, r = 300, 6000
        qid = np.sort(rng.integers(0, b, r))
        d2 = (rng.random(r) * 2).astype(np.float32)
        ids = rng.integers(0, 50_000, r)
        if case == "duplicates_in_a_list":  # equal distances, ids ascending in the result's order
            d2[1::2] = d2[0::2][: d2[1::2].size]
            ids[1::2] = ids[0::2][: ids[1::2].size] + 1
        elif case == "ties_across_lists":  # equal distances with the larger id first: lexsort's order
            d2[1::2] = d2[0::2][: d2[1::2].size]
            ids[1::2] = ids[0::2][: ids[1::2].size] - 1
        elif case == "negative_zero":
            d2[::50] = -0.0
            d2[1::50] = 0.0
        assert (_order_by_query_distance_id(qid, d2, ids) == np.lexsort((ids, d2, qid))).all()
        assert _order_by_query_distance_id(qid[:0], d2[:0], ids[:0]).size == 0


# ---------------------------------------------------------------------- recall_target
def _recall_on_own_points(index, nprobe):
    """recall@n of ``query`` at ``nprobe`` probes on the points ``recall_target`` measures."""
    q = torch.randperm(index.num_points, generator=torch.Generator().manual_seed(index.seed + 1))[
        : index.recall_queries
    ]
    exact = index.exact_query(index.states[q], index.rel_goals[q], exclude=q)
    saved = index._search_index.nprobe
    index._search_index.nprobe = nprobe
    index._saturated_share = 0.0
    got = index.query(index.states[q], index.rel_goals[q], exclude=q, gather=False)
    index._search_index.nprobe = saved
    hits = sum(
        len(set(got["index"][i][got["mask"][i]].tolist()) & set(exact["index"][i][exact["mask"][i]].tolist()))
        for i in range(q.numel())
    )
    return hits / int(exact["mask"].sum())


class TestRecallTarget:
    def test_fewest_doubled_probes_reaching_the_target(self):
        s, g = _clustered(20_000, num_blobs=40, spread=0.6, seed=21)
        index = NeighbourIndex(num_neighbours=8, radius=2.0, flat_max_size=1000, ivf_nprobe=1, recall_target=0.97)
        index.build(s, g)
        assert index.index_type == "ivf" and index.nprobe > 1  # one probe is not enough on this data
        chosen = index.nprobe
        # the measured recall is the recall of query() at that count on the same points; half as
        # many probes miss the target
        assert index.measured_recall == pytest.approx(_recall_on_own_points(index, chosen))
        assert index.measured_recall >= 0.97
        assert _recall_on_own_points(index, chosen // 2) < 0.97
        # the same points and seed choose the same count
        again = NeighbourIndex(num_neighbours=8, radius=2.0, flat_max_size=1000, ivf_nprobe=1, recall_target=0.97)
        again.build(s, g)
        assert again.nprobe == chosen and again.measured_recall == index.measured_recall

    def test_off_by_default_and_on_flat(self):
        s, g = _clustered(20_000, seed=3)
        index = NeighbourIndex(flat_max_size=1000, ivf_nprobe=3)
        index.build(s, g)
        assert index.nprobe == 3 and index.measured_recall is None
        flat = NeighbourIndex(recall_target=0.9)
        flat.build(*_clustered(500))
        assert flat.index_type == "flat" and flat.nprobe is None and flat.measured_recall is None

    def test_bad_values(self):
        for bad in (0, 0.0, 1.5, -0.1, True, "0.9"):
            with pytest.raises(ValueError, match="recall_target"):
                NeighbourIndex(recall_target=bad)
        with pytest.raises(ValueError, match="recall_queries"):
            NeighbourIndex(recall_queries=0)
