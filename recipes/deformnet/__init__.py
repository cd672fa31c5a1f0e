"""The DeformNet recipe: deformnet.py (hydra main), deformnet_utils.py (make_* factories), config.yaml."""
