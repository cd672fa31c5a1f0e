"""The chain learns: on SyntheticPoke the recipe's defaults beat doing nothing (slow: about 7 minutes).

Measured with these defaults (README, "Does it learn?"; 60 test episodes): seed 0 (this test) removed
+0.56 [+0.49, +0.63] of the No-op cost (0.44x), seed 1 +0.33 [+0.25, +0.40] (0.67x); the previous
defaults (horizon-1 planner) +0.21 [+0.03, +0.40]. It asserts the interval's lower end above zero and the
mean ratio below 0.6 (a return to the previous planner's 0.79x fails it).
"""
import json

import numpy as np
import pytest
from hydra import compose, initialize_config_module

from deformnet_recipes.deformnet import deformnet


@pytest.mark.slow
def test_deformnet_beats_noop_on_synthetic_poke_test_goals(tmp_path):
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        cfg = compose(config_name="config", overrides=["task=synthetic_poke", "seed=0", "logger.backend=none",
                                                      f"output_dir={tmp_path}"])
    results = deformnet.main(cfg)
    deformnet_cd = np.mean([e["chamfer_distance"] for e in results["DeformNet"]["episodes"]])
    noop_cd = np.mean([e["chamfer_distance"] for e in results["No-op"]["episodes"]])
    assert len(results["No-op"]["episodes"]) >= 20
    assert deformnet_cd < noop_cd, f"DeformNet CD {deformnet_cd:.5f} m is not below No-op's {noop_cd:.5f} m"
    assert results["DeformNet"]["reduction"]["low"] > 0, results["DeformNet"]["reduction"]
    assert deformnet_cd / noop_cd < 0.6, f"DeformNet at {deformnet_cd / noop_cd:.2f}x the No-op cost (measured 0.44x, 0.54x with the stop gate, 0.45x with decode_initial)"
    diagnostics = json.loads((tmp_path / "metrics.json").read_text())["diagnostics"][-1]
    # the rungs under it: the NeRF sees the object, the reward head ranks states on the test goals
    assert diagnostics["nerf/object_psnr"] > diagnostics["nerf/object_psnr_background"]
    assert diagnostics["reward/spearman_test"] > 0.3
