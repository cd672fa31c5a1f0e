"""What the stop gate does on evaluated episodes: replayed from an evaluation that logged the model's gain.

Evaluate with the gain logged and the gate open (``planning.stop_margin=-inf``), then replay a margin here:

    deformnet-rl evaluate checkpoint=<run>/checkpoint.pt planning.stop_margin=-inf evaluation.goal_split=train
    python scripts/stop_gate.py <run>/evaluate/metrics.json --margin 0

It prints, for the method (default the file's first), the mean final cost over the No-op's without the
gate and with it, the fraction of the No-op cost removed with its paired 95% bootstrap interval, the mean
number of steps kept, and how often the sign of the predicted gain matched the true change of the cost
(the gate's own rung: ~0.5 is a coin). A replay of the first episode equals the gated run: the policy acts the
same until it stops. The planner's generator runs on across episodes, so later episodes are the same gated policy
on other planner draws (a fair score of it, paired with the open run), not the gated run draw for draw. Choose a
margin on train goals, then score it on test goals. ``--margin auto`` replays
``planning.stop_margin=auto``: the model's one-step error norm, which the evaluation records under the method's
``"gate"`` entry.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from deformnet_rl.scoring import cost_of, cost_reduction, cost_source, gate_replay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path, help="metrics.json files evaluated with stop_margin=-inf")
    parser.add_argument("--margin", default="0",
                        help="stop when the predicted gain is <= this; 'auto': the model's one-step error norm "
                             "that the evaluation recorded (planning.stop_margin=auto)")
    parser.add_argument("--check", action="store_true",
                        help="replay planning.stop_check too: also stop when the other head's gain is <= 0 "
                             "(evaluated with planning.stop_check=true)")
    parser.add_argument("--method", default=None, help="the method to replay (default: each file's first)")
    args = parser.parse_args()
    for path in args.files:
        methods = json.loads(path.read_text())["methods"]
        method = args.method or next(iter(methods))
        if method not in methods or "No-op" not in methods:
            raise SystemExit(f"{path}: no {method!r} or 'No-op' method; it has {sorted(methods)}")
        entry = methods[method]
        name = (entry.get("reduction") or {}).get("cost_metric")
        if name is None:
            raise SystemExit(f"{path}: {method!r} has no 'reduction' entry naming its cost metric")
        metrics = [cost_source(name)]
        episodes = entry["episodes"]
        if args.margin == "auto":
            margin = (entry.get("gate") or {}).get("one_step_error_norm")
            if margin is None:
                raise SystemExit(f"{path}: --margin auto: {method!r} records no one_step_error_norm (evaluated "
                                 "before it was recorded, or without diagnostics); give the margin as a number")
        else:
            try:
                margin = float(args.margin)
            except ValueError:
                raise SystemExit(f"--margin: expected a number or 'auto', got {args.margin!r}") from None
        try:
            replay = gate_replay(episodes, metrics, margin, check=args.check)
        except ValueError as err:
            raise SystemExit(f"{path}: {err}") from None
        noop = {"costs": [cost_of(ep, metrics)[1] for ep in methods["No-op"]["episodes"]]}
        ungated = gate_replay(episodes, metrics, float("-inf"))
        noop_mean = float(np.mean(noop["costs"]))
        print(f"{path} ({method}, cost {name}, {len(episodes)} episodes)")
        for label, costs, steps in (("ungated", ungated["costs"], ungated["steps"]),
                                    (f"gate {margin:.3g}" + (" +check" if args.check else ""), replay["costs"],
                                     replay["steps"])):
            r = cost_reduction(costs, noop["costs"])
            print(f"  {label:>16}: cost / No-op {np.mean(costs) / noop_mean:.2f}, removed {r['mean']:+.2f} "
                  f"[{r['low']:+.2f}, {r['high']:+.2f}], steps {np.mean(steps):.1f}")
        print(f"  predicted gain's sign right on {replay['agreement']:.2f} of {replay['decisions']} steps taken")


if __name__ == "__main__":
    main()
