"""``deformnet-rl table``: argument checks before any run, cells as run folders, resume, the Table I files."""
import csv

import pytest
from test_dreamer_v2 import DREAMER_TINY
from test_recipe import TINY

from deformnet_recipes.cli import main as cli_main
from deformnet_recipes.table import parse_arguments, run_table, write_table

CELL = [o for o in TINY if not o.startswith("task=")] + [
    "collect.rounds=0", "diagnostics.enabled=false", "evaluation.compare_oracle=false", "evaluation.video=false",
    "logger.backend=none", "dynamics.ensemble.members=2", "dynamics.ensemble.hidden_dim=16",
    "dynamics.ensemble.depth=1", *[o for o in DREAMER_TINY if o.startswith("dreamer.")]]


@pytest.mark.parametrize("argv, match", [
    (["methods=[deformnet]", "seeds=[0]"], r"tasks=\[...\] is required"),
    (["tasks=[synthetic_poke]", "methods=[deformnet]", "seeds=[]"], "seeds: expected a non-empty list"),
    (["tasks=[synthetic_poke]", "methods=[deformnet]", "seeds=[0, x]"], "seeds: expected integers"),
    (["tasks=[synthetic_poke]", "methods=[deformnet]", "seeds=[0,0]"], "seeds: repeated"),
    (["tasks=[pinhc]", "methods=[deformnet]", "seeds=[0]"], r"tasks: unknown \['pinhc'\]; expected some of .*'pinch'"),
    (["tasks=[pinch]", "methods=[dreamer]", "seeds=[0]"],
     r"unknown 'dreamer'; available: \['deformnet', 'dreamer_v2', 'nerf_dy', 'nerf_rl', 'ppo'\]"),
    (["tasks=[pinch]", "methods=[deformnet]", "seeds=[0]", "preset=fast"], "preset: unknown 'fast'"),
    (["tasks=[pinch]", "methods=[deformnet]", "seed=0"], r"the table takes lists, seeds=\[...\]"),
])
def test_bad_arguments_stop_before_any_run_with_the_valid_choices(argv, match, tmp_path, capsys):
    with pytest.raises(ValueError, match=match):
        parse_arguments([*argv, f"output_dir={tmp_path}"])
    assert cli_main(["table", *argv, f"output_dir={tmp_path}"]) == 2
    assert "deformnet-rl table:" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran


def test_table_runs_every_cell_once_and_writes_table_one(tmp_path):
    """Every method once (each cell is its recipe in a process of its own), then DeformNet over two seeds in the
    same folder: a table started again runs only the cells it lacks, and every number says how many seeds."""
    every = parse_arguments(["tasks=[synthetic_poke]", "methods=[deformnet,nerf_dy,ppo,nerf_rl,dreamer_v2]",
                             "seeds=[0]", f"output_dir={tmp_path}", *CELL])
    result = run_table(every)
    assert result["failed"] == []
    for method in ("deformnet", "nerf_dy", "ppo", "nerf_rl", "dreamer_v2"):
        assert (tmp_path / "synthetic_poke" / method / "seed0" / "metrics.json").exists()
    with open(tmp_path / "table.csv") as f:
        rows = list(csv.DictReader(f))
    assert set(rows[0]) == {"task", "method", "metric", "mean", "std", "n"}
    methods = {r["method"] for r in rows}
    assert methods == {"DeformNet", "No-op", "Random", "NeRF-dy (ensemble of 2)", "PPO", "NeRF-RL", "Dreamer-V2"}
    assert {r["metric"] for r in rows} == {"chamfer_distance", "earth_movers_distance", "soft_iou"}
    assert all(r["n"] == "1" for r in rows)
    table = (tmp_path / "table.md").read_text()
    assert "| method | synthetic_poke CD | synthetic_poke EMD | synthetic_poke SIoU |" in table
    assert "| No-op |" in table and "1 seed(s) [0]" in table and "failed" not in table
    assert (tmp_path / "table.png").stat().st_size > 5_000
    # a second seed of DeformNet in the same folder runs that one cell only (a killed table started again)
    first_cell = tmp_path / "synthetic_poke" / "deformnet" / "seed0" / "metrics.json"
    mtime = first_cell.stat().st_mtime
    two = run_table(parse_arguments(["tasks=[synthetic_poke]", "methods=[deformnet]", "seeds=[0,1]",
                                     f"output_dir={tmp_path}", *CELL]))
    assert two["failed"] == [] and first_cell.stat().st_mtime == mtime
    assert (tmp_path / "synthetic_poke" / "deformnet" / "seed1" / "metrics.json").exists()
    with open(tmp_path / "table.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"DeformNet", "No-op", "Random"} and all(r["n"] == "2" for r in rows)
    assert "2 seed(s) [0, 1]" in (tmp_path / "table.md").read_text()
    # the first table again: nothing runs, the same figures
    assert run_table(every)["stats"] == result["stats"] and first_cell.stat().st_mtime == mtime


def test_a_failed_cell_is_reported_with_its_log_not_dropped(tmp_path):
    log = tmp_path / "synthetic_poke" / "deformnet" / "seed0" / "log.txt"
    cells = {("synthetic_poke", "deformnet", 0): {"status": "failed", "dir": log.parent, "log": log, "ran": True}}
    result = write_table(tmp_path, ["synthetic_poke"], ["deformnet"], [0], cells)
    assert result["failed"] == [("synthetic_poke", "deformnet", 0, log)]
    assert f"**failed**: synthetic_poke / deformnet / seed 0: see {log}" in (tmp_path / "table.md").read_text()
