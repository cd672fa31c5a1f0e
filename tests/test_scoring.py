"""deformnet_rl.scoring: bootstrap intervals, the fraction of the No-op cost removed, the results table."""
import doctest

import numpy as np
import pytest

import deformnet_rl.scoring as scoring_module
from deformnet_rl.scoring import (
    bootstrap_interval,
    cost_metric_name,
    cost_of,
    cost_reduction,
    results_table,
    summarise,
)


def test_bootstrap_interval_contains_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    widths = []
    for n in (10, 100, 1000):
        values = rng.normal(3.0, 1.0, size=n)
        low, high = bootstrap_interval(values, num_resamples=2000, seed=1)
        assert low < values.mean() < high
        widths.append(high - low)
    assert widths[0] > widths[1] > widths[2]
    # ~ 2 * 1.96 / sqrt(n) for unit std: about 0.124 at n = 1000
    assert 0.09 < widths[2] < 0.16


def test_bootstrap_interval_is_deterministic_per_seed_and_degenerate_for_constant_values():
    values = np.random.default_rng(0).normal(size=20)
    assert bootstrap_interval(values, num_resamples=500, seed=3) == bootstrap_interval(values, num_resamples=500, seed=3)
    assert bootstrap_interval(values, num_resamples=500, seed=3) != bootstrap_interval(values, num_resamples=500, seed=4)
    assert bootstrap_interval([1.5] * 4) == (1.5, 1.5)
    assert bootstrap_interval([2.0]) == (2.0, 2.0)


def test_bootstrap_interval_widens_with_confidence():
    values = np.random.default_rng(0).normal(size=50)
    low90, high90 = bootstrap_interval(values, confidence=0.9)
    low99, high99 = bootstrap_interval(values, confidence=0.99)
    assert low99 < low90 < high90 < high99


def test_bootstrap_interval_in_chunks_matches_its_size(monkeypatch):
    # long evaluations resample in chunks; the statistics must not depend on where the chunks end
    monkeypatch.setattr(scoring_module, "_CHUNK", 7)
    values = np.random.default_rng(0).normal(size=5)
    low, high = bootstrap_interval(values, num_resamples=101)
    assert low < values.mean() < high


def test_reduction_of_identical_lists_is_zero_with_a_degenerate_interval():
    costs = [0.02, 0.05, 0.01, 0.04]
    r = cost_reduction(costs, list(costs))
    assert r == {"mean": 0.0, "low": 0.0, "high": 0.0, "n": 4, "confidence": 0.95}


def test_half_the_cost_removes_half():
    noop = np.random.default_rng(0).uniform(0.01, 0.05, size=20)
    r = cost_reduction(noop / 2, noop)
    assert r["mean"] == pytest.approx(0.5)
    assert r["low"] == pytest.approx(0.5) and r["high"] == pytest.approx(0.5)  # the ratio never varies
    assert r["n"] == 20


def test_reduction_interval_is_paired():
    # the goals differ a lot, the method removes about 30% of each: pairing keeps the interval narrow,
    # while resampling the two lists independently would span most of [-1, 1]
    rng = np.random.default_rng(0)
    noop = rng.uniform(0.01, 0.2, size=30)
    method = noop * rng.uniform(0.6, 0.8, size=30)
    r = cost_reduction(method, noop, seed=2)
    assert r["low"] < r["mean"] < r["high"]
    assert 0.2 < r["low"] and r["high"] < 0.4
    # worse than doing nothing is a negative reduction
    assert cost_reduction(noop * 1.5, noop)["mean"] == pytest.approx(-0.5)


@pytest.mark.parametrize(
    ("method", "noop", "match"),
    [
        ([1.0, 2.0], [1.0, 2.0, 3.0], "same length, got 2 and 3"),
        ([], [], "method_costs: expected at least one value"),
        ([1.0, float("nan")], [1.0, 2.0], r"method_costs: 1 non-finite value\(s\).*episode\(s\) \[1\]"),
        ([1.0, 2.0], [float("inf"), 2.0], r"noop_costs: 1 non-finite"),
        ([1.0, 2.0], [0.0, 0.0], "non-positive mean No-op cost"),
        ([[1.0, 2.0]], [[1.0, 2.0]], "expected a 1-d sequence"),
        (["a", "b"], [1.0, 2.0], "method_costs: expected a sequence of numbers"),
    ],
)
def test_cost_reduction_rejects_bad_inputs(method, noop, match):
    with pytest.raises(ValueError, match=match):
        cost_reduction(method, noop)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"confidence": 1.0}, r"confidence: expected a number in \(0, 1\), got 1.0"),
        ({"confidence": 0}, "confidence"),
        ({"num_resamples": 0}, "num_resamples: expected a positive integer, got 0"),
        ({"num_resamples": 10.0}, "num_resamples"),
        ({"seed": 1.5}, "seed: expected an integer"),
    ],
)
def test_bootstrap_interval_rejects_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bootstrap_interval([1.0, 2.0], **kwargs)
    with pytest.raises(ValueError, match=match):
        cost_reduction([1.0, 2.0], [1.0, 2.0], **kwargs)


def test_bootstrap_interval_rejects_empty_and_non_finite_values():
    with pytest.raises(ValueError, match="values: expected at least one value"):
        bootstrap_interval([])
    with pytest.raises(ValueError, match=r"values: 2 non-finite"):
        bootstrap_interval([1.0, float("nan"), float("-inf")])


def test_cost_of_takes_the_first_cost_like_metric():
    row = {"chamfer_distance": 0.02, "earth_movers_distance": 0.01, "soft_iou": 0.6, "d2cd": 0.03}
    assert cost_of(row, ["chamfer_distance", "earth_movers_distance", "soft_iou"]) == ("chamfer_distance", 0.02)
    assert cost_of(row, ["soft_iou", "d2cd"]) == ("d2cd", 0.03)
    assert cost_of(row, ["earth_movers_distance", "soft_iou"]) == ("earth_movers_distance", 0.01)
    name, value = cost_of(row, ["soft_iou"])
    assert name == "1 - soft_iou" and value == pytest.approx(0.4)
    with pytest.raises(ValueError, match="none of \\['reward'\\] can serve as a cost"):
        cost_metric_name(["reward"])
    with pytest.raises(ValueError, match="no 'd2cd' entry"):
        cost_of({"soft_iou": 0.5}, ["d2cd"])


def test_summarise_scales_and_rejects_missing_metrics():
    episodes = [{"chamfer_distance": 0.01, "soft_iou": 0.5}, {"chamfer_distance": 0.03, "soft_iou": 0.7}]
    s = summarise(episodes, ["chamfer_distance", "soft_iou"], {"chamfer_distance": 100.0})
    assert s["chamfer_distance"] == {"mean": pytest.approx(2.0), "std": pytest.approx(1.0), "n": 2, "scale": 100.0}
    assert s["soft_iou"]["scale"] == 1.0 and s["soft_iou"]["mean"] == pytest.approx(0.6)
    with pytest.raises(ValueError, match=r"no 'd2cd' entry in episode\(s\) \[0, 1\]"):
        summarise(episodes, ["d2cd"], {})
    with pytest.raises(ValueError, match="at least one episode"):
        summarise([], ["d2cd"], {})


def test_summarise_is_still_importable_from_the_recipe_utils():
    from deformnet_recipes.deformnet.deformnet_utils import summarise as old

    assert old is summarise


def _results(metrics, scale):
    noop = [{"chamfer_distance": 0.04, "soft_iou": 0.5}, {"chamfer_distance": 0.02, "soft_iou": 0.6}]
    mpc = [{"chamfer_distance": 0.02, "soft_iou": 0.7}, {"chamfer_distance": 0.01, "soft_iou": 0.8}]
    rand = [{"chamfer_distance": 0.05, "soft_iou": 0.4}, {"chamfer_distance": 0.02, "soft_iou": 0.5}]
    out = {}
    for name, episodes in (("MPC", mpc), ("No-op", noop), ("Random", rand)):
        costs = [cost_of(ep, metrics)[1] for ep in episodes]
        out[name] = {"summary": summarise(episodes, metrics, scale), "episodes": episodes,
                     "reduction": cost_reduction(costs, [cost_of(ep, metrics)[1] for ep in noop])}
    return out


def test_results_table_has_a_row_per_method_and_the_reduction_column():
    metrics = ["chamfer_distance", "soft_iou"]
    table = results_table(_results(metrics, {"chamfer_distance": 100.0}), metrics, "chamfer_distance",
                          num_episodes=2, seed=1000)
    lines = table.splitlines()
    assert lines[0] == "| method | CD (x100) | SIoU | removed of No-op cost (CD) |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2] == "| MPC | 1.500 ± 0.500 | 0.750 ± 0.050 | +0.50 [+0.50, +0.50] |"
    assert lines[3] == "| No-op | 3.000 ± 1.000 | 0.550 ± 0.050 | — |"
    assert lines[4].startswith("| Random | 3.500 ± 1.500 | 0.450 ± 0.050 | -0.17 [")
    assert lines[5] == ""
    assert lines[6].startswith("2 episodes, seed 1000 (episode i seeded 1000 + i);")
    assert "95% paired bootstrap interval" in lines[6]


def test_results_table_for_a_soft_iou_only_task_reduces_one_minus_soft_iou():
    metrics = ["soft_iou"]
    results = _results(metrics, {})
    # No-op 1 - SIoU: 0.5, 0.4 (mean 0.45); MPC: 0.3, 0.2 (mean 0.25) -> 1 - 0.25 / 0.45
    assert results["MPC"]["reduction"]["mean"] == pytest.approx(1 - 0.25 / 0.45)
    table = results_table(results, metrics, cost_metric_name(metrics))
    assert table.splitlines()[0] == "| method | SIoU | removed of No-op cost (1 - SIoU) |"
    assert len(table.splitlines()) == 5  # no footer without num_episodes / seed


def test_results_table_rejects_missing_summaries():
    with pytest.raises(ValueError, match="results: expected at least one method"):
        results_table({}, ["chamfer_distance"], "chamfer_distance")
    with pytest.raises(ValueError, match=r"results\['MPC'\]: expected a 'summary' entry"):
        results_table({"MPC": {"episodes": []}}, ["chamfer_distance"], "chamfer_distance")
    results = _results(["chamfer_distance"], {})
    with pytest.raises(ValueError, match=r"results\['MPC'\]\['summary'\]: no \['d2cd'\]"):
        results_table(results, ["d2cd"], "chamfer_distance")


def test_docstring_examples_run():
    result = doctest.testmod(scoring_module)
    assert result.attempted >= 10 and result.failed == 0


def test_cost_by_step_holds_an_ended_episode_at_its_last_value_and_names_a_missing_trace():
    from deformnet_rl.scoring import cost_by_step, step_table

    rows = [{"per_step": {"soft_iou": [0.2, 0.6, 0.4]}}, {"per_step": {"soft_iou": [0.4, 1.0]}}]
    # the cost of a SIoU task is 1 - SIoU; the second episode ended (its goal reached) after one step
    np.testing.assert_allclose(cost_by_step(rows, ["soft_iou"], 2), [0.7, 0.2, 0.3])
    with pytest.raises(ValueError, match=r"episodes\[0\]: no 'per_step' trace of 'chamfer_distance'"):
        cost_by_step([{"chamfer_distance": 0.1}], ["chamfer_distance"], 1)
    with pytest.raises(ValueError, match="no 'No-op' row"):
        step_table({"MPC": {"episodes": rows}}, ["soft_iou"], 2)
    table = step_table({"MPC": {"episodes": rows}, "No-op": {"episodes": [{"per_step": {"soft_iou": [0.2]}},
                                                                          {"per_step": {"soft_iou": [0.4]}}]}},
                       ["soft_iou"], 2)
    assert table.splitlines()[-1] == "| MPC | 0.29 | 0.43 |"  # 0.2 / 0.7 and 0.3 / 0.7


def test_gate_replay_stops_at_the_first_decision_without_gain_and_scores_siou_as_a_cost():
    from deformnet_rl.scoring import gate_replay

    rows = [
        # SIoU rises, then falls: the gate at 0 stops before the third step (gain -0.2), cost 1 - 0.6
        {"per_step": {"soft_iou": [0.2, 0.5, 0.6, 0.4]}, "predicted_gain": [0.3, 0.1, -0.2]},
        # stopped before acting: the start state's cost
        {"per_step": {"soft_iou": [0.3]}, "predicted_gain": [-1.0], "stopped": True},
    ]
    out = gate_replay(rows, ["soft_iou"], 0.0)
    assert out["costs"] == pytest.approx([0.4, 0.7]) and out["steps"] == [2, 0]
    # the signs of the 3 steps taken: right, right, right (a predicted loss that was a true loss)
    assert out["decisions"] == 3 and out["agreement"] == 1.0
    # the gate open: every step is kept
    assert gate_replay(rows, ["soft_iou"], float("-inf"))["costs"] == pytest.approx([0.6, 0.7])
    with pytest.raises(ValueError, match=r"episodes\[0\]: needs 'predicted_gain'.*stop_margin=-inf"):
        gate_replay([{"per_step": {"soft_iou": [0.2, 0.5]}}], ["soft_iou"], 0.0)
    # with the other head's check: the first row now stops before its second step (check -0.1), the second
    # row's check is positive but its own gain already stops it
    rows[0]["predicted_gain_check"], rows[1]["predicted_gain_check"] = [0.2, -0.1, 0.4], [0.5]
    out = gate_replay(rows, ["soft_iou"], 0.0, check=True)
    assert out["costs"] == pytest.approx([0.5, 0.7]) and out["steps"] == [1, 0]
    with pytest.raises(ValueError, match=r"episodes\[1\]: check=True needs 'predicted_gain_check'"):
        gate_replay([rows[0], {**rows[1], "predicted_gain_check": []}], ["soft_iou"], 0.0, check=True)


def test_gate_calibration_plots_every_decision_and_names_a_file_without_gains(tmp_path):
    import json
    import sys
    from pathlib import Path

    from script_runner import run_script

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "scripts"))
    try:
        from gate_calibration import decisions
    finally:
        sys.path.pop(0)
    entry = {"episodes": [{"per_step": {"chamfer_distance": [2.0, 1.0, 1.5]}, "predicted_gain": [3.0, 0.5]},
                          {"per_step": {"chamfer_distance": [4.0]}, "predicted_gain": [-1.0], "stopped": True}],
             "reduction": {"cost_metric": "chamfer_distance"}, "gate": {"one_step_error_norm": 1.2}}
    gain, removed, first = decisions(entry, ["chamfer_distance"])
    # executed decisions only; removed as a fraction of the episode's start cost
    assert gain.tolist() == [3.0, 0.5] and removed == pytest.approx([0.5, -0.25]) and first.tolist() == [True, False]
    good = tmp_path / "run" / "evaluate" / "metrics.json"
    good.parent.mkdir(parents=True)
    good.write_text(json.dumps({"methods": {"DeformNet": entry, "No-op": {"episodes": []}}}))
    out = tmp_path / "fig.png"
    run = run_script([sys.executable, "scripts/gate_calibration.py", str(good), "--out", str(out)])
    assert run.returncode == 0, run.stderr
    assert out.stat().st_size > 5_000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"methods": {"DeformNet": {**entry, "episodes": [{"per_step": {}}]}}}))
    run = run_script([sys.executable, "scripts/gate_calibration.py", str(bad), "--out", str(out)])
    assert run.returncode != 0 and "no 'predicted_gain'; evaluate with planning.stop_margin=-inf" in run.stderr
    # stop_gate.py --margin auto needs the recorded norm, and says so
    del entry["gate"]
    bad.write_text(json.dumps({"methods": {"DeformNet": entry, "No-op": {"episodes": entry["episodes"]}}}))
    run = run_script([sys.executable, "scripts/stop_gate.py", str(bad), "--margin", "auto"])
    assert run.returncode != 0 and "records no one_step_error_norm" in run.stderr


def test_scored_gates_ratio_and_reduction_and_their_markdown_table():
    from deformnet_rl.scoring import gate_table, scored_gates

    replays = {"no gate": {"costs": [2.0, 4.0], "steps": [3, 3]}, "gate": {"costs": [1.0, 1.0], "steps": [0, 1]}}
    scored = scored_gates(replays, [2.0, 2.0], seed=0)
    assert scored["no gate"]["ratio"] == pytest.approx(1.5) and scored["gate"]["ratio"] == pytest.approx(0.5)
    assert scored["gate"]["reduction"]["mean"] == pytest.approx(0.5) and scored["gate"]["steps"] == [0, 1]
    table = gate_table(scored, first=("planner", "gate"), label=lambda name: ["p", name]).splitlines()
    assert table[0] == "| planner | gate | cost / No-op | removed [95%] | steps kept |"
    assert table[1] == "|---|---|---|---|---|"
    assert table[3] == "| p | gate | 0.50 | +0.50 [+0.50, +0.50] | 0.5 |"
    with pytest.raises(ValueError, match="noop_costs"):
        scored_gates(replays, [float("nan"), 1.0])
