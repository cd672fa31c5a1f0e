"""The NeRF-dy baseline recipe: nerf_dy.py (hydra main), nerf_dy.yaml (DeformNet's config with the MLP model)."""
