"""The NeRF-RL baseline recipe: nerf_rl.py (hydra main), nerf_rl.yaml (DeformNet's config; ppo: sets its PPO)."""
