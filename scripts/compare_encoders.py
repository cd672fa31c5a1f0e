"""Do two encoders rank held-out states by their true Chamfer distance differently, beyond the noise?

``representation.rounds=best`` keeps training the encoder and NeRF while each round's held-out ρ (the Spearman
correlation of embedding distance with true CD over pairs of states) is at least the best earlier round's. The
held-out set is small, so this script puts a paired 95% bootstrap interval (over states) on the difference
between two encoders, measured on the same held-out states:

    python scripts/compare_encoders.py results/run/checkpoint.pt:best results/run/checkpoint.pt
    python scripts/compare_encoders.py runA/checkpoint.pt runB/checkpoint.pt --heldout runA/heldout.pt

``PATH:best`` is the best round's encoder that a ``representation.rounds=best`` run keeps in its checkpoint;
``PATH`` alone the checkpoint's final encoder. The held-out states default to ``heldout.pt`` beside the first
checkpoint (the recipe's diagnostics trajectories, never trained on). It prints each encoder's ρ and
``rho_B - rho_A`` with its interval. Both checkpoints must be of the same task.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from deformnet_recipes.deformnet.deformnet_utils import checkpoint_config, make_representation
from deformnet_recipes.deformnet.rungs import heldout_states
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.diagnostics import encoder_rank_difference


def load_encoder(spec: str):
    """``PATH`` or ``PATH:best`` -> (the encoder with those weights, its task name)."""
    path, _, which = spec.partition(":")
    if which not in ("", "best"):
        raise SystemExit(f"compare_encoders: {spec!r}: expected PATH or PATH:best")
    state = load_checkpoint(path)
    cfg = checkpoint_config(state)
    encoder, _ = make_representation(cfg, None)
    if which == "best":
        best = state.get("rep_best_state")
        if best is None:
            raise SystemExit(f"compare_encoders: {path} holds no best round's encoder (it was not trained with "
                             "representation.rounds=best, or no round has been measured yet)")
        encoder.load_state_dict(best["encoder"])
    else:
        encoder.load_state_dict(state["encoder"])
    return encoder.cpu().eval(), cfg.task.name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", help="checkpoint of encoder A (PATH or PATH:best)")
    parser.add_argument("b", help="checkpoint of encoder B (PATH or PATH:best)")
    parser.add_argument("--heldout", type=Path, default=None, help="held-out trajectories (default: beside A)")
    parser.add_argument("--samples", type=int, default=2000, help="bootstrap resamples")
    args = parser.parse_args()
    (enc_a, task_a), (enc_b, task_b) = load_encoder(args.a), load_encoder(args.b)
    if task_a != task_b:
        raise SystemExit(f"compare_encoders: A is a {task_a!r} checkpoint and B a {task_b!r} one")
    heldout = args.heldout or Path(args.a.partition(":")[0]).parent / "heldout.pt"
    if not heldout.exists():
        raise SystemExit(f"compare_encoders: no held-out trajectories at {heldout} (pass --heldout)")
    clouds, particles = heldout_states(torch.load(heldout, weights_only=False))
    r = encoder_rank_difference(enc_a, enc_b, clouds, particles, samples=args.samples)
    print(f"{task_a}, {r['states']} held-out states ({r['states'] * (r['states'] - 1) // 2} pairs): "
          f"rho A {r['rho_a']:.3f}, rho B {r['rho_b']:.3f}, B - A {r['difference']:+.3f} "
          f"[{r['low']:+.3f}, {r['high']:+.3f}] (paired 95% bootstrap over states)")


if __name__ == "__main__":
    main()
