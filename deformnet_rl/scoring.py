"""Scoring of closed-loop evaluations: summaries, the No-op baseline and bootstrap intervals.

An evaluation runs every method on the same goals and seeds (episode ``i`` seeded ``seed + i``), so the
episodes of two methods are *paired*. The No-op baseline is the start state of each episode (nothing
done); a method's headline number is the fraction of the No-op cost it removes,
``1 - mean(method cost) / mean(No-op cost)`` (``1``: every goal reached, ``0``: no better than doing
nothing, negative: worse than doing nothing), with a paired percentile bootstrap interval.

Which metric is the "cost" follows :func:`cost_of`: ``chamfer_distance`` if the task reports it, else
``d2cd``, else ``earth_movers_distance``, else ``1 - soft_iou`` (soft IoU is higher-is-better, so it
cannot be a cost itself).

Only numpy is needed; episodes are plain ``dict`` rows ``{metric: float, ...}``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "SHORT_NAMES",
    "bootstrap_interval",
    "cost_metric_name",
    "cost_of",
    "cost_by_step",
    "gate_replay",
    "gate_table",
    "scored_gates",
    "cost_reduction",
    "cost_source",
    "cost_trace",
    "results_table",
    "step_ratios",
    "step_table",
    "short_name",
    "summarise",
]

SHORT_NAMES = {"chamfer_distance": "CD", "earth_movers_distance": "EMD", "soft_iou": "SIoU", "d2cd": "D2CD"}
# Lower-is-better metrics that can serve as the cost, in order of preference.
_COSTS = ("chamfer_distance", "d2cd", "earth_movers_distance")
# Higher-is-better metrics in [0, 1]: their cost is ``1 - value``.
_SCORES = ("soft_iou",)
# Bootstrap resamples are drawn in chunks of about this many indices, so memory stays bounded for long
# evaluations (10 000 resamples x 100 000 episodes would otherwise be 8 GB of indices).
_CHUNK = 1 << 22


# ---------------------------------------------------------------------------------------------- checks
def _finite_1d(values, name: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a sequence of numbers, got {type(values).__name__}") from err
    if array.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d sequence of per-episode values, got shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"{name}: expected at least one value, got an empty sequence")
    bad = ~np.isfinite(array)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} non-finite value(s) (NaN/inf) at episode(s) "
                         f"{np.flatnonzero(bad)[:10].tolist()}")
    return array


def _check_resampling(confidence, num_resamples, seed) -> None:
    if not isinstance(confidence, (int, float)) or not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    if isinstance(num_resamples, bool) or not isinstance(num_resamples, int) or num_resamples < 1:
        raise ValueError(f"num_resamples: expected a positive integer, got {num_resamples!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed: expected an integer, got {seed!r}")


def _resampled_indices(n: int, num_resamples: int, seed: int):
    """Yields ``(chunk, n)`` arrays of episode indices drawn with replacement, ``num_resamples`` rows in all."""
    rng = np.random.default_rng(seed)
    per_chunk = max(1, _CHUNK // n)
    for start in range(0, num_resamples, per_chunk):
        yield rng.integers(0, n, size=(min(per_chunk, num_resamples - start), n))


def _percentiles(statistics: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(statistics, [alpha, 1.0 - alpha])
    return float(low), float(high)


# ------------------------------------------------------------------------------------------- intervals
def bootstrap_interval(values, *, confidence: float = 0.95, num_resamples: int = 10_000,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``.

    Resamples the values with replacement ``num_resamples`` times and returns the ``(1 - confidence) / 2``
    and ``(1 + confidence) / 2`` quantiles of the resampled means. Deterministic for a given ``seed``.

    Args:
        values (sequence of float): one value per episode; finite, at least one.
        confidence (float, optional): coverage of the interval, in ``(0, 1)``. Defaults to ``0.95``.
        num_resamples (int, optional): bootstrap resamples. Defaults to ``10_000``.
        seed (int, optional): seed of the resampling generator. Defaults to ``0``.

    Returns:
        ``(low, high)``, floats with ``low <= high``.

    Raises:
        ValueError: empty or non-finite ``values``, or a bad ``confidence`` / ``num_resamples`` / ``seed``.

    Examples:
        >>> low, high = bootstrap_interval([1.0, 2.0, 3.0, 4.0], seed=0)
        >>> low < 2.5 < high
        True
        >>> bootstrap_interval([2.0, 2.0, 2.0])
        (2.0, 2.0)
    """
    _check_resampling(confidence, num_resamples, seed)
    array = _finite_1d(values, "values")
    means = np.concatenate([array[idx].mean(axis=1) for idx in _resampled_indices(array.size, num_resamples, seed)])
    return _percentiles(means, confidence)


def cost_reduction(method_costs, noop_costs, *, confidence: float = 0.95, num_resamples: int = 10_000,
                   seed: int = 0) -> dict:
    """The fraction of the No-op cost a method removes, with a paired bootstrap interval.

    ``reduction = 1 - mean(method_costs) / mean(noop_costs)`` over paired episodes (episode ``i`` of both
    lists has the same goal and seed). The interval resamples episode *indices* and takes both lists at
    the same indices (a paired bootstrap of the ratio of means), so the goal-to-goal spread that both
    share does not widen it.

    Args:
        method_costs (sequence of float): the method's cost after each episode.
        noop_costs (sequence of float): the cost of each episode's start state, same length; its mean
            must be positive.
        confidence (float, optional): coverage of the interval, in ``(0, 1)``. Defaults to ``0.95``.
        num_resamples (int, optional): bootstrap resamples. Defaults to ``10_000``.
        seed (int, optional): seed of the resampling generator. Defaults to ``0``.

    Returns:
        ``{"mean": float, "low": float, "high": float, "n": int, "confidence": float}``.

    Raises:
        ValueError: empty or non-finite inputs, lists of different lengths, a No-op mean that is not
            positive, or a bad ``confidence`` / ``num_resamples`` / ``seed``.

    Examples:
        >>> r = cost_reduction([1.0, 2.0, 1.5], [2.0, 4.0, 3.0])
        >>> r["mean"], r["low"], r["high"], r["n"]
        (0.5, 0.5, 0.5, 3)
        >>> cost_reduction([1.0, 2.0], [1.0, 2.0])["mean"]
        0.0
    """
    _check_resampling(confidence, num_resamples, seed)
    method = _finite_1d(method_costs, "method_costs")
    noop = _finite_1d(noop_costs, "noop_costs")
    if method.size != noop.size:
        raise ValueError(f"method_costs and noop_costs must be paired episodes of the same length, got "
                         f"{method.size} and {noop.size}")
    if noop.mean() <= 0:
        raise ValueError(f"noop_costs: the fraction of the No-op cost is undefined for a non-positive mean "
                         f"No-op cost, got mean {noop.mean():g}")
    ratios = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for idx in _resampled_indices(method.size, num_resamples, seed):
            ratios.append(method[idx].mean(axis=1) / noop[idx].mean(axis=1))
    ratios = np.concatenate(ratios)
    # a resample can only have a zero No-op mean if some start states already cost 0: leave it out
    ratios = ratios[np.isfinite(ratios)]
    low, high = _percentiles(1.0 - ratios, confidence)
    return {"mean": float(1.0 - method.mean() / noop.mean()), "low": low, "high": high, "n": int(method.size),
            "confidence": float(confidence)}


# ------------------------------------------------------------------------------------------- the cost
def cost_metric_name(metrics: Sequence[str]) -> str:
    """Which quantity is the cost of a task reporting ``metrics`` (see :func:`cost_of`).

    Examples:
        >>> cost_metric_name(["chamfer_distance", "earth_movers_distance", "soft_iou"])
        'chamfer_distance'
        >>> cost_metric_name(["soft_iou"])
        '1 - soft_iou'
    """
    metrics = list(metrics)
    for name in _COSTS:
        if name in metrics:
            return name
    for name in _SCORES:
        if name in metrics:
            return f"1 - {name}"
    raise ValueError(f"metrics: none of {metrics} can serve as a cost; expected one of "
                     f"{[*_COSTS, *_SCORES]}")


def cost_source(cost_name: str) -> str:
    """The metric a cost named by :func:`cost_metric_name` is read from.

    Examples:
        >>> cost_source("chamfer_distance"), cost_source("1 - soft_iou")
        ('chamfer_distance', 'soft_iou')
    """
    return cost_name[len("1 - "):] if cost_name.startswith("1 - ") else cost_name


def cost_of(episode_row: Mapping, metrics: Sequence[str]) -> tuple[str, float]:
    """The cost of one episode row: the task's first cost-like metric.

    The rule, in order: ``chamfer_distance`` if it is in ``metrics``, else ``d2cd``, else
    ``earth_movers_distance``, else ``1 - soft_iou`` (soft IoU is higher-is-better, so it cannot be a
    cost as it is). The cost is unscaled (``table_scale`` does not apply; the reduction is a ratio anyway).

    Args:
        episode_row (mapping): an episode's ``{metric: value}``.
        metrics (sequence of str): the task's reported metrics.

    Returns:
        ``(name, value)``, e.g. ``("chamfer_distance", 0.012)`` or ``("1 - soft_iou", 0.3)``.

    Raises:
        ValueError: no metric of ``metrics`` can be a cost, or the row lacks it.

    Examples:
        >>> cost_of({"chamfer_distance": 0.02, "soft_iou": 0.7}, ["chamfer_distance", "soft_iou"])
        ('chamfer_distance', 0.02)
        >>> name, value = cost_of({"soft_iou": 0.75}, ["soft_iou"])
        >>> name, value
        ('1 - soft_iou', 0.25)
    """
    name = cost_metric_name(metrics)
    source = cost_source(name)
    if source not in episode_row:
        raise ValueError(f"episode_row: no {source!r} entry for the cost {name!r}; the row has {sorted(episode_row)}")
    value = float(episode_row[source])
    return name, (1.0 - value if source != name else value)


def short_name(metric: str) -> str:
    """The table's short name of a metric (or of a ``"1 - metric"`` cost).

    Examples:
        >>> short_name("chamfer_distance"), short_name("1 - soft_iou"), short_name("reward")
        ('CD', '1 - SIoU', 'reward')
    """
    if metric.startswith("1 - "):
        return "1 - " + short_name(metric[len("1 - "):])
    return SHORT_NAMES.get(metric, metric)


# ---------------------------------------------------------------------------------------------- tables
def summarise(episodes: Sequence[Mapping], metrics: Sequence[str], scale: Mapping) -> dict:
    """Mean and std over episodes of each metric's final value, scaled for the table.

    Args:
        episodes (sequence of mapping): per episode ``{metric: value, ...}``.
        metrics (sequence of str): the metrics to summarise.
        scale (mapping): metric -> factor (``1`` where absent), e.g. ``{"chamfer_distance": 100.0}``.

    Returns:
        ``{metric: {"mean", "std", "n", "scale"}}`` (population std, scaled values).

    Raises:
        ValueError: no episodes, or an episode without one of ``metrics``.

    Examples:
        >>> s = summarise([{"chamfer_distance": 0.01}, {"chamfer_distance": 0.03}], ["chamfer_distance"],
        ...               {"chamfer_distance": 100.0})
        >>> s["chamfer_distance"]
        {'mean': 2.0, 'std': 1.0, 'n': 2, 'scale': 100.0}
    """
    if len(episodes) == 0:
        raise ValueError("episodes: expected at least one episode row, got none")
    out = {}
    for name in metrics:
        missing = [i for i, ep in enumerate(episodes) if name not in ep]
        if missing:
            raise ValueError(f"episodes: no {name!r} entry in episode(s) {missing[:10]}")
        factor = float(scale.get(name, 1.0))
        values = np.asarray([ep[name] for ep in episodes], dtype=np.float64) * factor
        out[name] = {"mean": float(values.mean()), "std": float(values.std()), "n": int(values.size),
                     "scale": factor}
    return out


def _format_reduction(reduction) -> str:
    if not reduction:
        return "—"
    return f"{reduction['mean']:+.2f} [{reduction['low']:+.2f}, {reduction['high']:+.2f}]"


def results_table(results: Mapping[str, Mapping], metrics: Sequence[str], cost_metric: str, *,
                  num_episodes: int | None = None, seed: int | None = None, reference: str = "No-op") -> str:
    """One Markdown table of every method: metrics as ``mean ± std`` and the No-op cost removed.

    Rows follow the order of ``results``. The last column is the method's ``"reduction"``
    (:func:`cost_reduction`) as ``mean [low, high]``; ``—`` for the ``reference`` row (the No-op itself)
    and for a method without one. Metric headers are short (CD, EMD, SIoU, D2CD) with the table scale,
    e.g. ``CD (x100)``. With ``num_episodes`` and ``seed``, a footer line says how the episodes were run.

    Args:
        results (mapping): method -> ``{"summary": summarise(...), "reduction": cost_reduction(...) or
            None, ...}`` (other entries, e.g. ``"episodes"``, are ignored).
        metrics (sequence of str): the columns, each present in every summary.
        cost_metric (str): the cost the reductions are of (:func:`cost_of`'s name), for the header.
        num_episodes (int, optional): episodes per method, for the footer.
        seed (int, optional): the seed of episode 0 (episode ``i`` is seeded ``seed + i``), for the footer.
        reference (str, optional): the baseline row. Defaults to ``"No-op"``.

    Returns:
        The table, lines joined by ``"\\n"``, no trailing newline.

    Raises:
        ValueError: no methods or metrics, or a method without a summary of one of ``metrics``.

    Examples:
        >>> summary = lambda cd: {"chamfer_distance": {"mean": cd, "std": 0.1, "n": 2, "scale": 100.0}}
        >>> results = {
        ...     "MPC": {"summary": summary(1.0),
        ...             "reduction": {"mean": 0.5, "low": 0.4, "high": 0.6, "confidence": 0.95}},
        ...     "No-op": {"summary": summary(2.0), "reduction": None},
        ... }
        >>> print(results_table(results, ["chamfer_distance"], "chamfer_distance", num_episodes=2, seed=7))
        | method | CD (x100) | removed of No-op cost (CD) |
        |---|---|---|
        | MPC | 1.000 ± 0.100 | +0.50 [+0.40, +0.60] |
        | No-op | 2.000 ± 0.100 | — |
        <BLANKLINE>
        2 episodes, seed 7 (episode i seeded 7 + i); removed of No-op cost = 1 - mean(CD) / mean(No-op CD), 95% paired bootstrap interval
    """
    metrics = list(metrics)
    if not results:
        raise ValueError("results: expected at least one method, got none")
    if not metrics:
        raise ValueError("metrics: expected at least one metric, got none")
    for method, entry in results.items():
        summary = entry.get("summary") if isinstance(entry, Mapping) else None
        if summary is None:
            raise ValueError(f"results[{method!r}]: expected a 'summary' entry, got {type(entry).__name__} "
                             f"{sorted(entry) if isinstance(entry, Mapping) else ''}")
        missing = [m for m in metrics if m not in summary]
        if missing:
            raise ValueError(f"results[{method!r}]['summary']: no {missing}; it has {sorted(summary)}")
    first = next(iter(results.values()))["summary"]
    cost = short_name(cost_metric)
    headers = [short_name(m) + (f" (x{first[m]['scale']:g})" if first[m].get("scale", 1) != 1 else "") for m in metrics]
    lines = [
        "| method | " + " | ".join([*headers, f"removed of No-op cost ({cost})"]) + " |",
        "|---|" + "---|" * (len(metrics) + 1),
    ]
    for method, entry in results.items():
        summary = entry["summary"]
        cells = [f"{summary[m]['mean']:.3f} ± {summary[m]['std']:.3f}" for m in metrics]
        cells.append("—" if method == reference else _format_reduction(entry.get("reduction")))
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    if num_episodes is not None or seed is not None:
        run = []
        if num_episodes is not None:
            run.append(f"{num_episodes} episodes")
        if seed is not None:
            run.append(f"seed {seed} (episode i seeded {seed} + i)")
        # the interval's level as the reductions report it (one level per table)
        levels = {r["confidence"] for r in (e.get("reduction") for e in results.values()) if r and "confidence" in r}
        level = f"{100 * levels.pop():g}% " if len(levels) == 1 else ""
        lines += ["", f"{', '.join(run)}; removed of No-op cost = 1 - mean({cost}) / mean(No-op {cost}), "
                      f"{level}paired bootstrap interval"]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------- cost by step
def cost_by_step(episodes: Sequence[Mapping], metrics: Sequence[str], steps: int) -> np.ndarray:
    """Mean cost over episodes at the start (index 0) and after each of ``steps`` steps.

    Each episode row carries ``"per_step"``: ``{metric: [value at the start, after step 1, ...]}`` (what
    the recipe's evaluation records). An episode that ended before ``steps`` (its goal reached) keeps its
    last value: nothing acts on it after the end. The cost is :func:`cost_of`'s. It answers "which step
    helps and which undoes?", e.g. a first step that halves the cost and later ones that add it back.

    Args:
        episodes (sequence of mapping): episode rows with a ``"per_step"`` entry.
        metrics (sequence of str): the task's metrics (the cost is chosen from them).
        steps (int): the episode length (``env.max_steps``); the result has ``steps + 1`` entries.

    Returns:
        ``(steps + 1,)`` float64 array of mean costs.

    Raises:
        ValueError: no episodes, ``steps < 0``, or a row without a ``"per_step"`` trace of the cost.

    Examples:
        >>> rows = [{"per_step": {"chamfer_distance": [2.0, 1.0, 3.0]}},
        ...         {"per_step": {"chamfer_distance": [2.0, 0.0]}}]     # ended after one step
        >>> cost_by_step(rows, ["chamfer_distance"], 2).tolist()
        [2.0, 0.5, 1.5]
    """
    if len(episodes) == 0:
        raise ValueError("episodes: expected at least one episode row, got none")
    if steps < 0:
        raise ValueError(f"steps: expected >= 0, got {steps}")
    name = cost_metric_name(metrics)
    out = np.empty((len(episodes), steps + 1), dtype=np.float64)
    for i, ep in enumerate(episodes):
        values = cost_trace(ep, name, f"episodes[{i}]")[: steps + 1]
        out[i, : values.size] = values
        out[i, values.size:] = values[-1]
    return out.mean(axis=0)


def cost_trace(episode_row: Mapping, cost_name: str, where: str) -> np.ndarray:
    """The row's ``per_step`` trace of the cost ``cost_name`` (``1 - soft_iou`` turned into a cost)."""
    source = cost_source(cost_name)
    trace = (episode_row.get("per_step") or {}).get(source)
    if not trace:
        raise ValueError(f"{where}: no 'per_step' trace of {source!r} (the cost {cost_name!r})")
    values = np.asarray(trace, dtype=np.float64)
    return 1.0 - values if source != cost_name else values


def gate_replay(episodes: Sequence[Mapping], metrics: Sequence[str], margin: float, *, check: bool = False) -> dict:
    """Replay the stop gate on episodes evaluated with its gain logged (``planning.stop_margin=-inf``).

    Each row carries ``per_step`` (the cost's trace) and ``predicted_gain`` (the model's gain at every
    decision). A gate with ``margin`` ends an episode before the first decision whose gain is ``<= margin``,
    so its final cost is the trace's value at that decision; the policy's choices up to there are the same
    (it acts the same until it stops), so the replay is what the gated run gives, without re-running the
    simulator: exactly for the first episode; for later ones only in distribution where the planner draws from a
    generator that runs on across episodes (the recipe's: after an episode the gate cut short, the gated run's
    planner has drawn less than the open run's). Use it to see what the gate does, not to pick a margin on the
    goals it is scored on. With ``check`` it replays ``planning.stop_check`` too: rows also carry ``predicted_gain_check`` (the other
    head's gain), and a decision stops when either gain is ``<=`` its margin (``margin``, 0 for the check).

    Returns:
        dict with ``costs`` (per episode, the gated final cost), ``steps`` (steps it kept),
        ``agreement`` (over executed decisions, the fraction where the predicted gain's sign matches the true
        change of the cost, a decrease being a gain; ``nan`` without decisions) and ``decisions``.

    Raises:
        ValueError: a row without ``predicted_gain`` (or, with ``check``, without ``predicted_gain_check`` of
            the same length), or without the cost's trace.

    Examples:
        >>> rows = [{"per_step": {"chamfer_distance": [2.0, 1.0, 3.0]}, "predicted_gain": [0.5, -0.1]}]
        >>> out = gate_replay(rows, ["chamfer_distance"], 0.0)
        >>> out["costs"], out["steps"], out["agreement"]
        ([1.0], [1], 1.0)
        >>> rows[0]["predicted_gain_check"] = [-0.2, 0.3]
        >>> gate_replay(rows, ["chamfer_distance"], 0.0, check=True)["costs"]
        [2.0]
    """
    name = cost_metric_name(metrics)
    costs, kept, agree, decisions = [], [], 0, 0
    for i, ep in enumerate(episodes):
        gains = ep.get("predicted_gain")
        if gains is None:
            raise ValueError(f"episodes[{i}]: needs 'predicted_gain' and a 'per_step' trace of "
                             f"{cost_source(name)!r}; evaluate with planning.stop_margin=-inf to log the gain")
        cost = cost_trace(ep, name, f"episodes[{i}]")
        stops = [g <= margin for g in gains]
        if check:
            checks = ep.get("predicted_gain_check")
            if checks is None or len(checks) != len(gains):
                raise ValueError(f"episodes[{i}]: check=True needs 'predicted_gain_check' beside 'predicted_gain' "
                                 "(as many); evaluate with planning.stop_margin=-inf planning.stop_check=true")
            stops = [s or c <= 0 for s, c in zip(stops, checks, strict=True)]
        stop = min(next((k for k, s in enumerate(stops) if s), len(cost) - 1), len(cost) - 1)
        costs.append(float(cost[stop]))
        kept.append(stop)
        for k in range(min(len(gains), len(cost) - 1)):
            decisions += 1
            agree += (gains[k] > 0) == bool(cost[k + 1] < cost[k])
    return {"costs": costs, "steps": kept, "agreement": agree / decisions if decisions else float("nan"),
            "decisions": decisions}


def scored_gates(replays: Mapping[str, Mapping], noop_costs: Sequence[float], *, seed: int = 0) -> dict:
    """Each :func:`gate_replay` result with its ``ratio`` (mean cost / mean No-op cost) and ``reduction``
    (:func:`cost_reduction` against ``noop_costs``, the same episodes): ``{name: {costs, steps, ratio, reduction}}``."""
    noop = float(np.mean(_finite_1d(noop_costs, "noop_costs")))
    return {name: {"costs": g["costs"], "steps": g["steps"], "ratio": float(np.mean(g["costs"]) / noop),
                   "reduction": cost_reduction(g["costs"], noop_costs, seed=seed)} for name, g in replays.items()}


def gate_table(scored: Mapping[str, Mapping], *, first: Sequence[str] = ("gate",), label=lambda name: [name]) -> str:
    """A markdown table of :func:`scored_gates`: ``first`` columns (``label(name)`` fills them), then the cost over
    the No-op's, the removed fraction with its interval and the mean steps kept."""
    lines = ["| " + " | ".join([*first, "cost / No-op", "removed [95%]", "steps kept"]) + " |",
             "|" + "---|" * (len(first) + 3)]
    for name, g in scored.items():
        lines.append("| " + " | ".join([*label(name), f"{g['ratio']:.2f}", _format_reduction(g["reduction"]),
                                        f"{np.mean(g['steps']):.1f}"]) + " |")
    return "\n".join(lines)


def step_ratios(results: Mapping[str, Mapping], metrics: Sequence[str], steps: int, *,
                reference: str = "No-op") -> dict[str, np.ndarray]:
    """Each method's :func:`cost_by_step` (start and after every step) divided by the ``reference``'s
    mean start cost; the methods whose episodes carry ``"per_step"`` traces, the reference left out.

    Raises:
        ValueError: no ``reference`` row, or its mean start cost is 0.

    Examples:
        >>> results = {"MPC": {"episodes": [{"per_step": {"chamfer_distance": [2.0, 1.0, 3.0]}}]},
        ...            "No-op": {"episodes": [{"per_step": {"chamfer_distance": [2.0]}}]}}
        >>> {k: v.tolist() for k, v in step_ratios(results, ["chamfer_distance"], 2).items()}
        {'MPC': [1.0, 0.5, 1.5]}
    """
    if reference not in results:
        raise ValueError(f"results: no {reference!r} row to divide by; it has {sorted(results)}")
    base = cost_by_step(results[reference]["episodes"], metrics, 0)[0]
    if base == 0:
        raise ValueError(f"results[{reference!r}]: the mean start cost is 0, no ratio to it")
    ratios = {}
    for method, entry in results.items():
        episodes = entry.get("episodes") or []
        if method != reference and episodes and all("per_step" in ep for ep in episodes):
            ratios[method] = cost_by_step(episodes, metrics, steps) / base
    return ratios


def step_table(results: Mapping[str, Mapping], metrics: Sequence[str], steps: int, *,
               reference: str = "No-op") -> str:
    """A Markdown table of each method's mean cost after each step, as a ratio to the ``reference`` cost.

    Rows are the methods of ``results`` whose episodes carry ``"per_step"`` traces (others are left out);
    the ``reference`` row is the start states' cost (``1`` in every column by definition, so it is not
    shown), and every cell is ``mean cost after step k / mean No-op cost``.

    Examples:
        >>> results = {"MPC": {"episodes": [{"per_step": {"chamfer_distance": [2.0, 1.0, 3.0]}}]},
        ...            "No-op": {"episodes": [{"per_step": {"chamfer_distance": [2.0]}}]}}
        >>> print(step_table(results, ["chamfer_distance"], 2))
        | method | CD / No-op after step 1 | 2 |
        |---|---|---|
        | MPC | 0.50 | 1.50 |
    """
    ratios = step_ratios(results, metrics, steps, reference=reference)
    cost = short_name(cost_metric_name(metrics))
    lines = ["| method | " + " | ".join([f"{cost} / {reference} after step 1", *map(str, range(2, steps + 1))]) + " |",
             "|---|" + "---|" * steps]
    lines += [f"| {method} | " + " | ".join(f"{r:.2f}" for r in r_k[1:]) + " |" for method, r_k in ratios.items()]
    return "\n".join(lines)
