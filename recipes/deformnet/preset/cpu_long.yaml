# @package _global_
# The longer CPU run (under an hour on 2 cores for Pinch): about 2x the random data of `cpu`, two MPC rounds,
# more dynamics updates, 10 test episodes. The NeRF keeps the quickstart's 200 updates per round: with 600
# the Pinch run ended at 1.37x the No-op cost, with 200 at 0.89x (seed 0, 10 episodes; docs/learning.md).
preset:
  name: cpu_long
env:
  preset: cpu
collect:
  random_trajectories: 30
  rounds: 2
  trajectories_per_round: 5
representation:
  nerf_hidden_dim: 128
  nerf_layers: 3
  updates: 200
  batch_size: 2
  # back to the round whose encoder ranks the held-out states best, frozen, when a later round ranks them worse: it
  # passed a rule fixed beforehand on six models' train goals (mean 0.96x -> 0.84x the No-op cost, none worse beyond
  # noise); on the test goals it helped Pinch (1.00x -> 0.60x, 0.94x -> 0.50x) and cost Push (1.14x -> 1.67x) and
  # Poke (0.82x -> 1.01x) (docs/learning.md, "Choosing the round by the encoder's rho"); at seed 1 a second rule fixed
  # beforehand kept it (train mean over eight pairs 0.94x -> 0.84x; test: Push 1.40x -> 1.05x, Poke 0.92x -> 0.91x)
  rounds: best
dynamics:
  updates: 1200
  # decode the first posterior too (DreamerV2's way): measured on this preset, seed 0, it left Poke level and
  # lowered the cost on Pinch (0.70x -> 0.66x the No-op's), Pile, Transport and Push (docs/learning.md, "Decoding the
  # first posterior"); SyntheticPoke sets it too; the quickstart (`cpu`) keeps eq. (4) as written: on its train goals
  # it raised the cost (session 56, seeds 0 and 1: 0.66x -> 0.70x; docs/learning.md, "Decoding the first posterior in
  # the quickstart")
  decode_initial: true
planning:
  # objective stays embedding_distance (the default): objective=auto (the head that ranks the held-out states against
  # the train goals better) passed a rule fixed beforehand on three saved models' train goals (Push 1.06x -> 1.00x,
  # Transport 1.13x -> 0.61x, Poke 0.91x -> 0.83x the No-op cost), then the whole recipe with it on Transport s0 ended
  # higher on the train goals of its diagnostics (0.87x -> 1.09x) and on the test goals (0.99x -> 1.12x), and Push's
  # model planned worse with the reward head on the test goals (1.33x -> 1.89x): an option, not this preset's default
  # (docs/learning.md, "Choosing the head by the train goals")
  # the gate acts only when the reward head agrees with the embedding distance: decided on the train goals, where it
  # never raised the cost (11 (task, objective) pairs, seed 0) and lowered it on Pile, Transport and Push (docs/learning.md,
  # "Asking the other head too"); on the test goals it pulls Pile and Push toward No-op and stops Transport's
  # good first pushes
  stop_check: true
  # stop_margin stays 0 (the default): margin=auto (act only on a gain above the model's one-step error norm) passed a
  # rule fixed beforehand on five models' train goals, then two more models' train goals contradicted it (Pinch
  # 0.75x -> 0.84x, Poke 0.83x -> 0.90x the No-op cost), so it is an option, not this preset's default (docs/learning.md,
  # "The margin at the model's own error")
evaluation:
  episodes: 10
diagnostics:
  # the diagnostics draw from a fork of torch's generator, so round 0 trains the model a run without them would:
  # beside the same seeds with the shared generator it ended lower in six of six Genesis pairs (Pinch s0-s2 0.60x,
  # 0.53x, 0.50x -> 0.55x, 0.50x, 0.49x; Poke s0-s2 1.02x, 0.91x, 0.98x -> 0.89x, 0.86x, 0.92x the No-op cost, test
  # goals, 10 episodes each; docs/learning.md, "The diagnostics on their own generator"); the quickstart (`cpu`) and
  # SyntheticPoke keep the shared one (SyntheticPoke s0: 0.45x shared, 0.50x own)
  own_rng: true
