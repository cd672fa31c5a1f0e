"""The PPO baseline recipe: ppo.py (hydra main), ppo.yaml (DeformNet's config; the ppo: section sets PPO)."""
