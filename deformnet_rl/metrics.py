"""Distances between point sets used to score deformable-object states against goals.

The four metrics of the paper's evaluation (Sec. IV, Table I), each between a point set ``X`` (e.g. the
simulator's particles) and a target ``Y`` (the goal's particles), with the Euclidean norm ``||.||``:

* :func:`chamfer_distance` (CD), not squared;
* :func:`earth_movers_distance` (EMD), exact optimal transport with uniform marginals;
* :func:`soft_iou` (SIoU), PlasticineLab's soft intersection over union of occupancy counts;
* :func:`d2cd` (D2CD), the paper's discrete-to-continuous distance to a target set or SDF.

Every metric takes ``(N, 3)`` torch tensors (numpy arrays and nested lists are accepted too) or batched
``(B, N, 3)`` ones, and returns a 0-d tensor or a ``(B,)`` tensor on the device of its first argument, in the
floating dtype the inputs promote to. ``N`` and ``M`` may differ. An unbatched target is compared with
every element of a batched first argument. Bad input (NaN/inf, an empty set, a last dimension other than
3, mismatched batch sizes, ill-formed bounds) raises ``ValueError`` saying what was seen.

The metrics are evaluation scores, not losses: they are computed without autograd, in float64 on the CPU
by scipy (``cKDTree``: exact nearest neighbours in ``O(N log M)`` time and ``O(N + M)`` memory, several
times faster than a dense ``torch.cdist`` on a small CPU, see ``benchmarks/metrics.py``) and POT
(``ot.emd2``: exact network simplex, faster here than ``scipy.optimize.linear_sum_assignment`` at
``N = M = 2048`` and also valid for ``N != M``).

Examples:
    >>> import torch
    >>> from deformnet_rl.metrics import chamfer_distance, compute_metrics
    >>> x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> chamfer_distance(x, x + torch.tensor([0.0, 0.5, 0.0]))
    tensor(1.)
    >>> compute_metrics(x, x, names=("chamfer_distance", "earth_movers_distance"))
    {'chamfer_distance': 0.0, 'earth_movers_distance': 0.0}
"""
from __future__ import annotations

import numbers
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import ot
import torch
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from deformnet_rl._validation import as_float_tensor, check_finite, check_last_dim

__all__ = [
    "chamfer_distance",
    "earth_movers_distance",
    "soft_iou",
    "d2cd",
    "METRICS",
    "compute_metrics",
]

# POT's default (100k) suffices for 2048 uniform points but not far beyond; the solver's status is
# checked after every call, so a large cap costs nothing on problems that converge early.
_EMD_MAX_ITERATIONS = 100_000_000

# Linear cell indices (i * r + j) * r + k must fit in int64: r^3 < 2^63.
_MAX_RESOLUTION = 2**21 - 1

SignedDistanceFunction = Callable[[torch.Tensor], torch.Tensor]


# --------------------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------------------
def _as_point_set(points, name: str) -> torch.Tensor:
    """Validate ``(N, 3)`` / ``(B, N, 3)`` points and return them as a float tensor."""
    t = as_float_tensor(points, name)
    if t.ndim not in (2, 3):
        raise ValueError(f"{name}: expected shape (N, 3) or (B, N, 3), got {tuple(t.shape)}")
    check_last_dim(t, 3, name, "xyz coordinates")
    if t.shape[-2] == 0:
        raise ValueError(f"{name}: empty point set, got shape {tuple(t.shape)}; expected at least one point")
    if t.ndim == 3 and t.shape[0] == 0:
        raise ValueError(f"{name}: empty batch, got shape {tuple(t.shape)}; expected at least one element")
    check_finite(t, name)
    return t


def _to_numpy_batch(t: torch.Tensor, batch_size: int) -> np.ndarray:
    """``(N, 3)`` or ``(B, N, 3)`` tensor -> contiguous float64 array ``(B, N, 3)``."""
    a = t.detach().to(device="cpu", dtype=torch.float64).numpy()
    if a.ndim == 2:
        a = np.broadcast_to(a, (batch_size, *a.shape))
    return np.ascontiguousarray(a)


def _point_set_pair(x, y, x_name: str, y_name: str):
    """Validate two point sets and return ``(x (B,N,3), y (B,M,3), batched, dtype, device)``.

    ``x`` and ``y`` are float64 numpy arrays; an unbatched set is repeated along a batched partner's batch.
    """
    tx = _as_point_set(x, x_name)
    ty = _as_point_set(y, y_name)
    if tx.ndim == 3 and ty.ndim == 3 and tx.shape[0] != ty.shape[0]:
        raise ValueError(
            f"mismatched batch sizes: {x_name} has shape {tuple(tx.shape)} (batch {tx.shape[0]}), "
            f"{y_name} has shape {tuple(ty.shape)} (batch {ty.shape[0]}); expected equal batch sizes "
            "or one unbatched (N, 3) set"
        )
    batched = tx.ndim == 3 or ty.ndim == 3
    batch_size = tx.shape[0] if tx.ndim == 3 else (ty.shape[0] if ty.ndim == 3 else 1)
    dtype = torch.promote_types(tx.dtype, ty.dtype)
    return _to_numpy_batch(tx, batch_size), _to_numpy_batch(ty, batch_size), batched, dtype, tx.device


def _as_result(values: Sequence[float], batched: bool, dtype: torch.dtype, device) -> torch.Tensor:
    out = torch.tensor(np.asarray(values, dtype=np.float64), dtype=dtype, device=device)
    return out if batched else out[0]


def _as_bounds(bounds) -> np.ndarray:
    """Validate ``bounds = (lo(3), hi(3))`` and return a float64 array ``(2, 3)``."""
    try:
        b = np.asarray(
            bounds.detach().cpu().numpy() if isinstance(bounds, torch.Tensor) else bounds, dtype=np.float64
        )
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"bounds: expected (lo, hi) with lo and hi of length 3, got {bounds!r}"
        ) from err
    if b.shape != (2, 3):
        raise ValueError(f"bounds: expected shape (2, 3) as (lo(3), hi(3)), got shape {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError(f"bounds: expected finite values, got {b.tolist()}")
    if not (b[0] < b[1]).all():
        raise ValueError(
            f"bounds: expected lo < hi on every axis, got lo={b[0].tolist()}, hi={b[1].tolist()}"
        )
    return b


def _as_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, numbers.Integral):
        raise TypeError(f"resolution: expected an int, got {type(resolution).__name__} {resolution!r}")
    if not 1 <= resolution <= _MAX_RESOLUTION:
        raise ValueError(f"resolution: expected an int >= 1 and <= {_MAX_RESOLUTION}, got {resolution}")
    return int(resolution)


# --------------------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------------------
def _nearest_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance from each ``query`` point ``(N, 3)`` to its nearest ``reference`` point."""
    # A k-d tree is exact and needs O(N + M) memory. One worker (the default): at N = M = 2048 on 2 cores
    # a CD took 5.4 ms with one and 7.0 ms with workers=-1, the threads cost more than they save.
    distances, _ = cKDTree(reference).query(query, k=1)
    return distances


def chamfer_distance(x, y) -> torch.Tensor:
    """Chamfer distance between two point sets (not squared).

    .. math::
        \\mathrm{CD}(X, Y) = \\frac{1}{|X|} \\sum_{x \\in X} \\min_{y \\in Y} \\|x - y\\|
                         + \\frac{1}{|Y|} \\sum_{y \\in Y} \\min_{x \\in X} \\|x - y\\|

    Symmetric; zero iff both sets hold the same points (counting duplicates as one).

    Args:
        x: ``(N, 3)`` or ``(B, N, 3)`` points, metres.
        y: ``(M, 3)`` or ``(B, M, 3)`` points, metres.

    Returns:
        0-d tensor, or ``(B,)`` when either input is batched; metres.

    Raises:
        ValueError: NaN/inf, an empty set, a last dimension other than 3 or mismatched batch sizes.
        TypeError: a non-numeric input.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[0.0, 0.0, 0.0]])
        >>> y = torch.tensor([[3.0, 4.0, 0.0], [0.0, 1.0, 0.0]])
        >>> chamfer_distance(x, y)  # x->y: 1; y->x: (5 + 1) / 2
        tensor(4.)
        >>> chamfer_distance(torch.rand(4, 100, 3), torch.rand(4, 80, 3)).shape
        torch.Size([4])
    """
    xs, ys, batched, dtype, device = _point_set_pair(x, y, "x", "y")
    values = [
        _nearest_distances(xb, yb).mean() + _nearest_distances(yb, xb).mean()
        for xb, yb in zip(xs, ys, strict=True)
    ]
    return _as_result(values, batched, dtype, device)


def _exact_emd(x: np.ndarray, y: np.ndarray) -> float:
    n, m = x.shape[0], y.shape[0]
    cost = cdist(x, y)  # (N, M) float64 Euclidean ground cost, computed without the |a|^2+|b|^2-2ab trick
    with warnings.catch_warnings():
        # POT warns on a failed solve; the status code is checked below and raised instead.
        warnings.simplefilter("ignore", UserWarning)
        value, log = ot.emd2(
            np.full(n, 1.0 / n), np.full(m, 1.0 / m), cost, numItermax=_EMD_MAX_ITERATIONS, log=True
        )
    if log["result_code"] != 1:
        raise RuntimeError(
            f"earth_movers_distance: the network simplex did not reach the optimum for |X|={n}, |Y|={m} "
            f"({log['warning']}); the result would not be exact"
        )
    return float(value)


def earth_movers_distance(x, y) -> torch.Tensor:
    """Exact earth mover's distance (1-Wasserstein) with uniform weights and Euclidean ground cost.

    .. math::
        \\mathrm{EMD}(X, Y) = \\min_{\\gamma \\ge 0,\\; \\gamma 1 = 1/|X|,\\; \\gamma^T 1 = 1/|Y|}
                          \\sum_{i, j} \\gamma_{ij} \\|x_i - y_j\\|

    For ``|X| = |Y|`` an optimal plan is a permutation (Birkhoff), so this is the mean distance of the
    optimal one-to-one matching. Solved exactly by POT's network simplex (``ot.emd2``), never by an
    entropic (Sinkhorn) approximation; a solve that stops before optimality raises. POT rather than
    ``scipy.optimize.linear_sum_assignment``: it also covers ``|X| != |Y|``, and at ``N = M = 2048`` it
    ran 2.4-10x faster (``benchmarks/metrics.py``). The dense ``(N, M)`` cost matrix takes ``8 N M`` bytes
    (32 MiB at 2048 x 2048).

    Args:
        x: ``(N, 3)`` or ``(B, N, 3)`` points, metres.
        y: ``(M, 3)`` or ``(B, M, 3)`` points, metres.

    Returns:
        0-d tensor, or ``(B,)`` when either input is batched; metres.

    Raises:
        ValueError: NaN/inf, an empty set, a last dimension other than 3 or mismatched batch sizes.
        RuntimeError: the solver stopped before optimality.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        >>> earth_movers_distance(x, x + torch.tensor([0.0, 0.0, 2.0]))  # every point moves by 2
        tensor(2.)
        >>> earth_movers_distance(x, torch.tensor([[0.0, 0.0, 0.0]]))  # half the mass moves by 1
        tensor(0.5000)
    """
    xs, ys, batched, dtype, device = _point_set_pair(x, y, "x", "y")
    return _as_result([_exact_emd(xb, yb) for xb, yb in zip(xs, ys, strict=True)], batched, dtype, device)


def _cell_counts(points: np.ndarray, bounds: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Occupied cells (linear indices) and their point counts; points outside ``bounds`` are ignored."""
    lo, hi = bounds
    points = points[np.all((points >= lo) & (points <= hi), axis=1)]
    ijk = np.floor((points - lo) / (hi - lo) * resolution).astype(np.int64)
    # The grid is closed at the top: a point on the upper face belongs to the last cell.
    np.minimum(ijk, resolution - 1, out=ijk)
    linear = (ijk[:, 0] * resolution + ijk[:, 1]) * resolution + ijk[:, 2]
    # Sparse counts: memory stays O(N) at any resolution instead of resolution^3.
    return np.unique(linear, return_counts=True)


def _soft_iou(x: np.ndarray, y: np.ndarray, bounds: np.ndarray, resolution: int, index: int) -> float:
    where = f" (batch element {index})" if index >= 0 else ""
    cells_a, a = _cell_counts(x, bounds, resolution)
    cells_b, b = _cell_counts(y, bounds, resolution)
    for name, counts in (("x", a), ("y", b)):
        if counts.size == 0:
            raise ValueError(
                f"soft_iou: no point of {name}{where} lies inside bounds lo={bounds[0].tolist()}, "
                f"hi={bounds[1].tolist()}; the soft IoU is undefined for an empty grid"
            )
    _, in_a, in_b = np.intersect1d(cells_a, cells_b, assume_unique=True, return_indices=True)
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    max_a, max_b = a.max(), b.max()
    intersection = (a[in_a] * b[in_b]).sum() / (max_a * max_b)
    union = a.sum() / max_a + b.sum() / max_b
    return float(intersection / (union - intersection))


def soft_iou(x, y, bounds, resolution: int = 64) -> torch.Tensor:
    """PlasticineLab's soft intersection over union of two point sets' occupancy grids.

    ``a`` and ``b`` count the points of ``x`` and ``y`` in each cell of a uniform ``resolution^3`` grid
    over ``bounds`` (points outside are ignored; the grid is closed, a point on the upper face falls in
    the last cell). With counts normalised by their maximum,

    .. math::
        I = \\frac{\\sum a b}{\\max a \\, \\max b}, \\qquad
        U = \\frac{\\sum a}{\\max a} + \\frac{\\sum b}{\\max b}, \\qquad
        \\mathrm{SIoU} = \\frac{I}{U - I} \\in [0, 1],

    as PlasticineLab's ``iou`` (Huang et al., 2021). Higher is better; symmetric in ``x`` and ``y``.

    Args:
        x: ``(N, 3)`` or ``(B, N, 3)`` points, metres.
        y: ``(M, 3)`` or ``(B, M, 3)`` points, metres.
        bounds: ``(lo, hi)``, each of length 3 (array-like ``(2, 3)``), metres, with ``lo < hi``; one
            grid for every batch element.
        resolution: cells per axis, ``>= 1``.

    Returns:
        0-d tensor, or ``(B,)`` when either input is batched.

    Raises:
        ValueError: bad points (see :func:`chamfer_distance`), bounds not ``(2, 3)``, non-finite or with
            ``lo >= hi``, ``resolution < 1``, or a set with no point inside ``bounds``.
        TypeError: a non-integer ``resolution``.

    Examples:
        >>> import torch
        >>> bounds = ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
        >>> x = torch.tensor([[0.25, 0.25, 0.25], [0.75, 0.75, 0.75]])
        >>> soft_iou(x, x, bounds, resolution=2)
        tensor(1.)
        >>> soft_iou(x, x[:1], bounds, resolution=2)  # I = 1, U = 2 + 1
        tensor(0.5000)
    """
    b = _as_bounds(bounds)
    res = _as_resolution(resolution)
    xs, ys, batched, dtype, device = _point_set_pair(x, y, "x", "y")
    values = [
        _soft_iou(xb, yb, b, res, i if batched else -1) for i, (xb, yb) in enumerate(zip(xs, ys, strict=True))
    ]
    return _as_result(values, batched, dtype, device)


def _d2cd_sdf(points: torch.Tensor, sdf: SignedDistanceFunction) -> torch.Tensor:
    query = points.detach().to(torch.float64)
    with torch.no_grad():
        raw = sdf(query)
    values = as_float_tensor(raw, "target(points)").to(device=query.device, dtype=torch.float64)
    expected = tuple(query.shape[:-1])
    if values.ndim == query.ndim and values.shape[-1] == 1:
        values = values[..., 0]
    if tuple(values.shape) != expected:
        raise ValueError(
            f"target(points): the signed distance function returned shape {tuple(values.shape)} for points "
            f"of shape {tuple(query.shape)}; expected {expected} or {(*expected, 1)}"
        )
    check_finite(values, "target(points)")
    # Points inside the target (sdf <= 0) are at distance 0 from it.
    return values.clamp_min(0.0).mean(dim=-1).to(points.dtype)


def d2cd(points, target) -> torch.Tensor:
    """Discrete-to-continuous distance from a point set to a target set (paper's D2CD).

    .. math::
        \\mathrm{D2CD}(O, S) = \\frac{1}{|O|} \\sum_{x \\in O} \\min_{y \\in S} \\|x - y\\|

    ``S`` is given either as a dense point sample (distance to the nearest sample, one half of the
    Chamfer distance) or as a signed distance function ``sdf`` (negative inside), in which case the
    distance of ``x`` is ``max(sdf(x), 0)``. Not symmetric.

    Args:
        points: ``(N, 3)`` or ``(B, N, 3)`` points ``O``, metres.
        target: ``(M, 3)`` / ``(B, M, 3)`` points sampling ``S``, or a callable mapping a float64 tensor
            ``(..., N, 3)`` (the shape of ``points``, on its device) to signed distances ``(..., N)`` or
            ``(..., N, 1)``, metres. It is called once, under ``torch.no_grad()``.

    Returns:
        0-d tensor, or ``(B,)`` when ``points`` (or a point ``target``) is batched; metres.

    Raises:
        ValueError: bad points (see :func:`chamfer_distance`), or an SDF returning a wrong shape or
            non-finite values.

    Examples:
        >>> import torch
        >>> def unit_sphere(p):
        ...     return p.norm(dim=-1) - 1.0
        >>> points = torch.tensor([[0.0, 0.0, 0.5], [0.0, 3.0, 0.0]])
        >>> d2cd(points, unit_sphere)  # (0 + 2) / 2
        tensor(1.)
        >>> d2cd(points, torch.tensor([[0.0, 0.0, 0.0]]))  # (0.5 + 3) / 2
        tensor(1.7500)
    """
    if callable(target):
        return _d2cd_sdf(_as_point_set(points, "points"), target)
    xs, ys, batched, dtype, device = _point_set_pair(points, target, "points", "target")
    values = [_nearest_distances(xb, yb).mean() for xb, yb in zip(xs, ys, strict=True)]
    return _as_result(values, batched, dtype, device)


METRICS: dict[str, Callable[..., torch.Tensor]] = {
    "chamfer_distance": chamfer_distance,
    "earth_movers_distance": earth_movers_distance,
    "soft_iou": soft_iou,
    "d2cd": d2cd,
}
"""Metric name -> function; the names are the keys :func:`compute_metrics` reports."""


def compute_metrics(
    particles,
    goal_particles,
    names: Sequence[str] = ("chamfer_distance", "earth_movers_distance", "soft_iou"),
    bounds=None,
    resolution: int = 64,
) -> dict[str, float | list[float]]:
    """Score ``particles`` against ``goal_particles`` with several metrics of :data:`METRICS`.

    A convenience for environments reporting episode scores: each metric is called as
    ``METRICS[name](particles, goal_particles)``, with ``bounds`` and ``resolution`` for ``soft_iou``.

    Args:
        particles: ``(P, 3)`` or ``(B, P, 3)`` current particles, metres.
        goal_particles: ``(Q, 3)`` or ``(B, Q, 3)`` goal particles (for ``names=("d2cd",)`` also a signed
            distance function, see :func:`d2cd`).
        names: metric names, keys of :data:`METRICS`; the default is the paper's Push/Pinch/Poke/Pile set.
        bounds: ``(lo(3), hi(3))`` grid bounds, required when ``"soft_iou"`` is requested.
        resolution: ``soft_iou`` cells per axis.

    Returns:
        ``{name: value}`` in the order of ``names``: floats, or lists of ``B`` floats for batched input.

    Raises:
        ValueError: an unknown or repeated name, ``soft_iou`` without ``bounds``, or a metric's own errors.

    Examples:
        >>> import torch
        >>> p = torch.tensor([[0.25, 0.25, 0.25], [0.75, 0.75, 0.75]])
        >>> goal = p + torch.tensor([0.0, 0.0, 0.125])  # each particle 12.5 cm below its goal, same cells
        >>> compute_metrics(p, goal, bounds=([0.0] * 3, [1.0] * 3), resolution=2)
        {'chamfer_distance': 0.25, 'earth_movers_distance': 0.125, 'soft_iou': 1.0}
    """
    if isinstance(names, str):
        raise TypeError(f"names: expected a sequence of metric names, got the string {names!r}")
    names = list(names)
    if not names:
        raise ValueError("names: expected at least one metric name, got an empty sequence")
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise ValueError(f"names: unknown metric(s) {unknown}; expected names from {sorted(METRICS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"names: expected each metric once, got {names}")
    if "soft_iou" in names and bounds is None:
        raise ValueError("bounds: soft_iou needs grid bounds (lo(3), hi(3)); got None")
    scores: dict[str, float | list[float]] = {}
    for name in names:
        kwargs = {"bounds": bounds, "resolution": resolution} if name == "soft_iou" else {}
        value = METRICS[name](particles, goal_particles, **kwargs)
        scores[name] = value.item() if value.ndim == 0 else value.tolist()
    return scores
