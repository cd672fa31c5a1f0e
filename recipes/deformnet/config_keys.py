"""The recipe's config file and the keys it declares, readable without importing the recipe (torchrl, hydra, ...).

The CLI checks ``train``'s overrides with these before anything heavy is imported, so that a wrong key is reported
at once and Genesis can still be imported first (``deformnet_recipes.cli._import_genesis_first``).
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

__all__ = ["CONFIG_DIR", "known_config_keys", "leaf_keys"]

CONFIG_DIR = Path(__file__).parent


def leaf_keys(cfg, prefix: str = "") -> set[str]:
    """Every leaf key of ``cfg`` as a dotted name (``task.table_scale``, a free-form mapping, counts as one)."""
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=False)
    keys = set()
    for key, value in cfg.items():
        if key in ("defaults", "hydra"):
            continue
        name = f"{prefix}{key}"
        # table_scale is a free-form mapping metric -> factor
        if isinstance(value, dict) and name != "task.table_scale":
            keys |= leaf_keys(value, name + ".")
        else:
            keys.add(name)
    return keys


def known_config_keys() -> set[str]:
    """Every leaf key ``config.yaml`` declares (``task.table_scale`` counts as one)."""
    return leaf_keys(OmegaConf.load(CONFIG_DIR / "config.yaml"))
