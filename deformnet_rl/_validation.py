"""Input checks shared by the public entry points.

Every public function validates at its boundary and raises ``ValueError`` /
``TypeError`` naming the argument, what was seen and what was expected; code
inside the library then trusts its inputs.
"""
from __future__ import annotations

import torch

__all__ = ["as_float_tensor", "check_finite", "check_last_dim"]


def as_float_tensor(x, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Return ``x`` as a floating point tensor, or raise ``TypeError`` naming ``name``."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.as_tensor(x)
        except Exception as err:  # noqa: BLE001 - re-raised with the argument's name
            raise TypeError(f"{name}: expected a tensor or array, got {type(x).__name__}") from err
    if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64, torch.uint8, torch.int16)):
        raise TypeError(f"{name}: expected a real numeric tensor, got dtype {t.dtype}")
    if dtype is not None:
        t = t.to(dtype)
    elif not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    return t


def check_finite(t: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``t`` holds NaN or inf, saying how many."""
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        raise ValueError(
            f"{name}: {int(bad.sum())} non-finite value(s) (NaN/inf) in a tensor of shape {tuple(t.shape)}"
        )


def check_last_dim(t: torch.Tensor, size: int, name: str, what: str = "") -> None:
    """Raise ``ValueError`` unless ``t.shape[-1] == size``."""
    if t.ndim == 0 or t.shape[-1] != size:
        extra = f" ({what})" if what else ""
        raise ValueError(f"{name}: expected last dimension {size}{extra}, got shape {tuple(t.shape)}")
