"""deformnet_rl.metrics against brute-force references, hand-computed cases and every error path."""
import doctest
import itertools
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment, linprog

import deformnet_rl.metrics as metrics_module
from deformnet_rl.metrics import (
    METRICS,
    chamfer_distance,
    compute_metrics,
    d2cd,
    earth_movers_distance,
    soft_iou,
)

UNIT_BOUNDS = ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])


def _rng(seed=0):
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------------------------------------------
# brute-force references (numpy / itertools, no scipy spatial, no POT)
# ---------------------------------------------------------------------------------------------------------
def _pairwise(x, y):
    return np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1))


def _reference_chamfer(x, y):
    d = _pairwise(x, y)
    return d.min(1).mean() + d.min(0).mean()


def _reference_emd_permutations(x, y):
    """Exhaustive search over all one-to-one matchings, |X| = |Y| only."""
    d = _pairwise(x, y)
    n = len(x)
    return min(sum(d[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n))) / n


def _reference_emd_linprog(x, y):
    """The transport LP with uniform marginals solved by HiGHS, any |X|, |Y|."""
    n, m = len(x), len(y)
    cost = _pairwise(x, y).ravel()
    rows = np.zeros((n, n * m))
    cols = np.zeros((m, n * m))
    for i in range(n):
        rows[i, i * m:(i + 1) * m] = 1.0
    for j in range(m):
        cols[j, j::m] = 1.0
    res = linprog(
        cost,
        A_eq=np.vstack([rows, cols]),
        b_eq=np.concatenate([np.full(n, 1.0 / n), np.full(m, 1.0 / m)]),
        bounds=(0, None),
        method="highs",
    )
    assert res.status == 0
    return res.fun


def _reference_soft_iou(x, y, lo, hi, res):
    """Count points per cell by looping over every cell of the grid."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    step = (hi - lo) / res

    def counts(p):
        out = np.zeros((res, res, res))
        for i, j, k in itertools.product(range(res), repeat=3):
            c_lo = lo + step * np.array([i, j, k])
            c_hi = c_lo + step
            last = np.array([i, j, k]) == res - 1
            upper_ok = np.where(last, p <= hi, p < c_hi)
            out[i, j, k] = np.sum(np.all((p >= c_lo) & upper_ok, axis=1))
        return out

    a, b = counts(x), counts(y)
    intersection = (a * b).sum() / (a.max() * b.max())
    union = a.sum() / a.max() + b.sum() / b.max()
    return intersection / (union - intersection)


# ---------------------------------------------------------------------------------------------------------
# chamfer distance
# ---------------------------------------------------------------------------------------------------------
def test_chamfer_distance_of_hand_placed_points():
    x = torch.tensor([[0.0, 0.0, 0.0]])
    y = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    # x -> y: min(5, 2) = 2; y -> x: (5 + 2) / 2 = 3.5
    assert chamfer_distance(x, y).item() == pytest.approx(5.5, abs=1e-6)


def test_chamfer_distance_matches_brute_force_with_different_sizes():
    rng = _rng(1)
    x, y = rng.normal(size=(137, 3)), rng.normal(size=(59, 3)) + 0.3
    got = chamfer_distance(torch.from_numpy(x), torch.from_numpy(y))
    assert got.dtype == torch.float64
    assert got.item() == pytest.approx(_reference_chamfer(x, y), rel=1e-12)


def test_chamfer_distance_is_not_squared():
    x = torch.zeros(1, 3)
    y = torch.tensor([[0.0, 0.0, 3.0]])
    assert chamfer_distance(x, y).item() == pytest.approx(6.0)


def test_chamfer_distance_is_symmetric_and_zero_on_identical_sets():
    x, y = torch.rand(50, 3), torch.rand(70, 3)
    assert chamfer_distance(x, y).item() == pytest.approx(chamfer_distance(y, x).item(), rel=1e-6)
    assert chamfer_distance(x, x).item() == 0.0


def test_chamfer_distance_batched_equals_looped():
    x, y = torch.rand(4, 40, 3), torch.rand(4, 25, 3)
    batched = chamfer_distance(x, y)
    assert batched.shape == (4,)
    looped = torch.stack([chamfer_distance(x[i], y[i]) for i in range(4)])
    torch.testing.assert_close(batched, looped)


def test_unbatched_target_is_compared_with_every_batch_element():
    x, y = torch.rand(3, 30, 3), torch.rand(20, 3)
    for metric in (chamfer_distance, earth_movers_distance, d2cd):
        got = metric(x, y)
        assert got.shape == (3,)
        torch.testing.assert_close(got, torch.stack([metric(x[i], y) for i in range(3)]))
    assert chamfer_distance(y, x).shape == (3,)


def test_metrics_compute_in_float64_for_far_from_origin_float64_input():
    # 1 km from the origin with 0.1 mm offsets: float32 arithmetic would lose the offsets entirely.
    base = np.full((1, 3), 1000.0)
    x = base + np.array([[0.0, 0.0, 0.0]])
    y = base + np.array([[0.0, 0.0, 1e-4]])
    assert chamfer_distance(torch.from_numpy(x), torch.from_numpy(y)).item() == pytest.approx(2e-4, rel=1e-9)
    assert earth_movers_distance(torch.from_numpy(x), torch.from_numpy(y)).item() == pytest.approx(
        1e-4, rel=1e-9
    )


def test_result_dtype_and_type_follow_the_inputs():
    x32, y32 = torch.rand(10, 3), torch.rand(12, 3)
    assert chamfer_distance(x32, y32).dtype == torch.float32
    assert chamfer_distance(x32, y32.double()).dtype == torch.float64
    out = chamfer_distance(x32.numpy(), y32.numpy())  # numpy input
    assert isinstance(out, torch.Tensor) and out.ndim == 0
    assert out.item() == pytest.approx(chamfer_distance(x32, y32).item())
    ints = chamfer_distance([[0, 0, 0]], [[0, 0, 2]])  # integer lists become the default float dtype
    assert ints.dtype == torch.get_default_dtype() and ints.item() == pytest.approx(4.0)


def test_metrics_do_not_track_gradients():
    x = torch.rand(10, 3, requires_grad=True)
    assert not chamfer_distance(x, torch.rand(8, 3)).requires_grad


# ---------------------------------------------------------------------------------------------------------
# earth mover's distance
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_earth_movers_distance_matches_exhaustive_permutation_search(seed):
    rng = _rng(seed)
    x, y = rng.random((6, 3)), rng.random((6, 3))
    got = earth_movers_distance(torch.from_numpy(x), torch.from_numpy(y)).item()
    assert got == pytest.approx(_reference_emd_permutations(x, y), rel=1e-10)


def test_earth_movers_distance_with_unequal_sizes_matches_the_transport_lp():
    rng = _rng(3)
    x, y = rng.random((5, 3)), rng.random((7, 3)) + 0.2
    got = earth_movers_distance(torch.from_numpy(x), torch.from_numpy(y)).item()
    assert got == pytest.approx(_reference_emd_linprog(x, y), rel=1e-8)


def test_earth_movers_distance_matches_optimal_assignment_for_equal_sizes():
    rng = _rng(4)
    x, y = rng.random((200, 3)), rng.random((200, 3))
    d = _pairwise(x, y)
    r, c = linear_sum_assignment(d)
    got = earth_movers_distance(torch.from_numpy(x), torch.from_numpy(y)).item()
    assert got == pytest.approx(d[r, c].mean(), rel=1e-10)


def test_earth_movers_distance_of_a_translated_set_is_the_translation_length():
    # W1 >= |mean(X) - mean(Y)| = |t| and the identity matching attains it.
    x = torch.rand(64, 3, dtype=torch.float64)
    t = torch.tensor([0.3, -0.2, 0.6], dtype=torch.float64)
    assert earth_movers_distance(x, x + t).item() == pytest.approx(t.norm().item(), rel=1e-10)


def test_earth_movers_distance_splits_mass_between_unequal_sets():
    x = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    y = torch.tensor([[0.0, 0.0, 0.0]])
    # half the mass stays, half moves by 2
    assert earth_movers_distance(x, y).item() == pytest.approx(1.0)


def test_earth_movers_distance_is_symmetric_and_batched_equals_looped():
    x, y = torch.rand(3, 20, 3), torch.rand(3, 15, 3)
    batched = earth_movers_distance(x, y)
    torch.testing.assert_close(batched, torch.stack([earth_movers_distance(x[i], y[i]) for i in range(3)]))
    torch.testing.assert_close(batched, earth_movers_distance(y, x))


def test_earth_movers_distance_raises_when_the_solver_stops_early(monkeypatch):
    monkeypatch.setattr(metrics_module, "_EMD_MAX_ITERATIONS", 1)
    with pytest.raises(RuntimeError, match="did not reach the optimum"):
        earth_movers_distance(torch.rand(40, 3), torch.rand(40, 3))


# ---------------------------------------------------------------------------------------------------------
# soft IoU
# ---------------------------------------------------------------------------------------------------------
def test_soft_iou_of_hand_counted_cells():
    # resolution 2 over the unit cube: cells of 0.5 m.
    x = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.9, 0.9, 0.9]])  # a: 2 in cell 000, 1 in 111
    y = torch.tensor([[0.3, 0.3, 0.3], [0.9, 0.1, 0.1]])  # b: 1 in cell 000, 1 in cell 100
    # max a = 2, max b = 1; I = (2 * 1) / 2 = 1; U = 3 / 2 + 2 / 1 = 3.5; SIoU = 1 / 2.5
    assert soft_iou(x, y, UNIT_BOUNDS, resolution=2).item() == pytest.approx(0.4)


@pytest.mark.parametrize("res", [1, 3, 4])
def test_soft_iou_matches_brute_force_grid_counting(res):
    rng = _rng(res)
    lo, hi = [-0.5, 0.0, 0.1], [0.5, 0.8, 0.6]
    # points partly outside the bounds, which both implementations must ignore
    x = rng.uniform([-0.7, -0.1, 0.0], [0.7, 0.9, 0.7], size=(300, 3))
    y = rng.normal([0.1, 0.4, 0.35], 0.15, size=(200, 3))
    got = soft_iou(torch.from_numpy(x), torch.from_numpy(y), (lo, hi), resolution=res).item()
    assert got == pytest.approx(_reference_soft_iou(x, y, lo, hi, res), rel=1e-12)


def test_soft_iou_at_a_fine_resolution_counts_only_coincident_cells():
    # 2^20 cells per axis: sparse counting must not allocate the grid; two shared points of three.
    x = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]], dtype=torch.float64)
    y = x.clone()
    y[2] += 0.01
    # a = b = 1 per occupied cell: I = 2, U = 3 + 3, SIoU = 2 / 4
    assert soft_iou(x, y, UNIT_BOUNDS, resolution=2**20).item() == pytest.approx(0.5)


def test_soft_iou_ignores_points_outside_and_keeps_points_on_the_upper_face():
    x = torch.tensor([[1.0, 1.0, 1.0], [5.0, 0.5, 0.5]])  # on the upper corner -> last cell; outside
    y = torch.tensor([[0.9, 0.9, 0.9]])  # last cell
    assert soft_iou(x, y, UNIT_BOUNDS, resolution=4).item() == pytest.approx(1.0)


def test_soft_iou_is_one_for_identical_sets_zero_for_disjoint_and_symmetric():
    x = torch.rand(500, 3) * 0.5
    y = torch.rand(400, 3) * 0.5 + 0.5
    assert soft_iou(x, x, UNIT_BOUNDS, resolution=1).item() == pytest.approx(1.0)
    assert soft_iou(x, y + 0.01, UNIT_BOUNDS, resolution=8).item() == 0.0
    z = torch.rand(300, 3)
    assert soft_iou(x, z, UNIT_BOUNDS).item() == pytest.approx(soft_iou(z, x, UNIT_BOUNDS).item(), rel=1e-6)


def test_soft_iou_batched_equals_looped_and_accepts_tensor_bounds():
    x, y = torch.rand(3, 100, 3), torch.rand(3, 80, 3)
    bounds = torch.tensor(UNIT_BOUNDS)
    batched = soft_iou(x, y, bounds, resolution=5)
    torch.testing.assert_close(batched, torch.stack([soft_iou(x[i], y[i], UNIT_BOUNDS, 5) for i in range(3)]))


@pytest.mark.parametrize(
    "bounds, match",
    [
        ([0.0, 0.0, 0.0], r"shape \(2, 3\)"),
        (([0.0, 0.0], [1.0, 1.0]), r"shape \(2, 3\)"),
        (([0.0, 0.0, 1.0], [1.0, 1.0, 1.0]), "lo < hi"),
        (([0.0, 2.0, 0.0], [1.0, 1.0, 1.0]), "lo < hi"),
        (([0.0, 0.0, float("nan")], [1.0, 1.0, 1.0]), "finite"),
        ("cube", "bounds"),
    ],
)
def test_soft_iou_rejects_bad_bounds(bounds, match):
    with pytest.raises(ValueError, match=match):
        soft_iou(torch.rand(5, 3), torch.rand(5, 3), bounds)


def test_soft_iou_rejects_bad_resolution():
    x = torch.rand(5, 3)
    for bad in (0, -3, 2**21):
        with pytest.raises(ValueError, match=f"resolution: expected an int >= 1 and <= 2097151, got {bad}"):
            soft_iou(x, x, UNIT_BOUNDS, resolution=bad)
    for bad in (2.5, True, "64"):
        with pytest.raises(TypeError, match="resolution"):
            soft_iou(x, x, UNIT_BOUNDS, resolution=bad)


def test_soft_iou_raises_when_a_set_has_no_point_inside_the_grid():
    inside, outside = torch.rand(5, 3), torch.rand(5, 3) + 2.0
    with pytest.raises(ValueError, match="no point of y lies inside bounds"):
        soft_iou(inside, outside, UNIT_BOUNDS)
    with pytest.raises(ValueError, match=r"no point of x \(batch element 1\)"):
        soft_iou(torch.stack([inside, outside]), inside, UNIT_BOUNDS)


# ---------------------------------------------------------------------------------------------------------
# D2CD
# ---------------------------------------------------------------------------------------------------------
def _unit_sphere_sdf(p):
    return p.norm(dim=-1) - 1.0


def test_d2cd_to_points_matches_brute_force_and_is_not_symmetric():
    rng = _rng(5)
    x, y = rng.random((80, 3)), rng.random((30, 3)) * 2.0
    got = d2cd(torch.from_numpy(x), torch.from_numpy(y)).item()
    assert got == pytest.approx(_pairwise(x, y).min(1).mean(), rel=1e-12)
    assert got != pytest.approx(d2cd(torch.from_numpy(y), torch.from_numpy(x)).item(), rel=1e-3)


def test_d2cd_with_an_sdf_clamps_inside_points_to_zero():
    points = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 1.5], [3.0, 0.0, 0.0]])
    # distances: 0 (inside), 0.5, 2.0
    assert d2cd(points, _unit_sphere_sdf).item() == pytest.approx(2.5 / 3)


def test_d2cd_with_an_sdf_agrees_with_a_dense_surface_sample():
    # The closest point of a set outside the sphere lies on its surface: a dense surface sample must give
    # the same D2CD up to the sample spacing (about 0.03 m with 20k points on the unit sphere).
    g = torch.Generator().manual_seed(7)
    surface = torch.randn(20_000, 3, generator=g, dtype=torch.float64)
    surface = surface / surface.norm(dim=-1, keepdim=True)
    outside = torch.randn(200, 3, generator=g, dtype=torch.float64)
    outside = outside / outside.norm(dim=-1, keepdim=True) * (1.0 + torch.rand(200, 1, generator=g))
    exact = d2cd(outside, _unit_sphere_sdf).item()
    assert d2cd(outside, surface).item() == pytest.approx(exact, abs=0.01)


def test_d2cd_with_an_sdf_accepts_batches_and_trailing_singleton_output():
    points = torch.rand(4, 50, 3) * 3.0
    got = d2cd(points, _unit_sphere_sdf)
    assert got.shape == (4,)
    torch.testing.assert_close(got, torch.stack([d2cd(points[i], _unit_sphere_sdf) for i in range(4)]))
    torch.testing.assert_close(d2cd(points, lambda p: _unit_sphere_sdf(p)[..., None]), got)
    assert d2cd(points.numpy(), _unit_sphere_sdf).dtype == torch.float32


def test_d2cd_calls_the_sdf_with_float64_points_of_the_input_shape():
    seen = {}

    def sdf(p):
        seen["dtype"], seen["shape"] = p.dtype, tuple(p.shape)
        return _unit_sphere_sdf(p)

    d2cd(torch.rand(2, 7, 3), sdf)
    assert seen == {"dtype": torch.float64, "shape": (2, 7, 3)}


def test_d2cd_rejects_an_sdf_with_a_wrong_shape_or_non_finite_output():
    points = torch.rand(6, 3)
    with pytest.raises(ValueError, match=r"returned shape \(3,\) for points of shape \(6, 3\)"):
        d2cd(points, lambda p: p[:3, 0])
    with pytest.raises(ValueError, match="non-finite"):
        d2cd(points, lambda p: torch.full(p.shape[:-1], float("nan")))


# ---------------------------------------------------------------------------------------------------------
# errors shared by every metric
# ---------------------------------------------------------------------------------------------------------
def _call(metric, x, y):
    if metric is soft_iou:
        return metric(x, y, UNIT_BOUNDS)
    return metric(x, y)


ALL_METRICS = [chamfer_distance, earth_movers_distance, soft_iou, d2cd]


@pytest.mark.parametrize("metric", ALL_METRICS)
@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.tensor([[0.1, float("nan"), 0.2]]), "non-finite"),
        (torch.tensor([[0.1, float("inf"), 0.2]]), "non-finite"),
        (torch.zeros(0, 3), r"empty point set, got shape \(0, 3\)"),
        (torch.zeros(2, 0, 3), r"empty point set, got shape \(2, 0, 3\)"),
        (torch.zeros(0, 4, 3), "empty batch"),
        (torch.rand(5, 2), r"expected last dimension 3 \(xyz coordinates\), got shape \(5, 2\)"),
        (torch.rand(3), r"expected shape \(N, 3\) or \(B, N, 3\), got \(3,\)"),
        (torch.rand(2, 2, 5, 3), r"got \(2, 2, 5, 3\)"),
    ],
)
def test_metrics_reject_bad_point_sets_on_either_side(metric, bad, match):
    good = torch.rand(5, 3)
    with pytest.raises(ValueError, match=match):
        _call(metric, bad, good)
    with pytest.raises(ValueError, match=match):
        _call(metric, good, bad)


@pytest.mark.parametrize("metric", ALL_METRICS)
def test_metrics_reject_mismatched_batch_sizes(metric):
    with pytest.raises(ValueError, match=r"mismatched batch sizes.*batch 3.*batch 2"):
        _call(metric, torch.rand(3, 5, 3), torch.rand(2, 5, 3))


@pytest.mark.parametrize("metric", ALL_METRICS)
def test_metrics_reject_non_numeric_input(metric):
    with pytest.raises(TypeError, match="x|points"):
        _call(metric, torch.ones(5, 3, dtype=torch.bool), torch.rand(5, 3))
    with pytest.raises(TypeError):
        _call(metric, "points", torch.rand(5, 3))


# ---------------------------------------------------------------------------------------------------------
# registry and helper
# ---------------------------------------------------------------------------------------------------------
def test_registry_maps_names_to_the_metric_functions():
    assert METRICS == {
        "chamfer_distance": chamfer_distance,
        "earth_movers_distance": earth_movers_distance,
        "soft_iou": soft_iou,
        "d2cd": d2cd,
    }


def test_compute_metrics_returns_floats_equal_to_the_metric_functions():
    p, g = torch.rand(60, 3, dtype=torch.float64), torch.rand(50, 3, dtype=torch.float64)
    scores = compute_metrics(p, g, names=tuple(METRICS), bounds=UNIT_BOUNDS, resolution=8)
    assert list(scores) == list(METRICS)
    assert all(isinstance(v, float) for v in scores.values())
    assert scores["chamfer_distance"] == chamfer_distance(p, g).item()
    assert scores["earth_movers_distance"] == earth_movers_distance(p, g).item()
    assert scores["soft_iou"] == soft_iou(p, g, UNIT_BOUNDS, resolution=8).item()
    assert scores["d2cd"] == d2cd(p, g).item()


def test_compute_metrics_returns_lists_for_batches_and_accepts_an_sdf_goal_for_d2cd():
    scores = compute_metrics(torch.rand(2, 30, 3), torch.rand(30, 3), names=("chamfer_distance",))
    assert isinstance(scores["chamfer_distance"], list) and len(scores["chamfer_distance"]) == 2
    p = torch.tensor([[0.0, 0.0, 2.0]])
    assert compute_metrics(p, _unit_sphere_sdf, names=("d2cd",)) == {"d2cd": pytest.approx(1.0)}


def test_compute_metrics_rejects_bad_names_and_missing_bounds():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="unknown metric"):
        compute_metrics(p, p, names=("cd",))
    with pytest.raises(ValueError, match="each metric once"):
        compute_metrics(p, p, names=("d2cd", "d2cd"))
    with pytest.raises(ValueError, match="at least one"):
        compute_metrics(p, p, names=())
    with pytest.raises(TypeError, match="string"):
        compute_metrics(p, p, names="d2cd")
    with pytest.raises(ValueError, match="bounds: soft_iou needs grid bounds"):
        compute_metrics(p, p)


def test_docstring_examples_run():
    result = doctest.testmod(metrics_module, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 10 and result.failed == 0


def test_soft_iou_reference_sanity():
    # guard the brute-force reference itself on a case counted by hand
    x = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.9, 0.9, 0.9]])
    y = np.array([[0.3, 0.3, 0.3], [0.9, 0.1, 0.1]])
    assert math.isclose(_reference_soft_iou(x, y, *UNIT_BOUNDS, 2), 0.4)
