"""Crash-safe checkpoints.

A checkpoint is one ``torch.save`` payload written atomically: to a temporary file in the same folder,
flushed and fsync'ed, then renamed over the target (``os.replace`` is atomic on POSIX). A SIGKILL at any
moment therefore leaves either the previous checkpoint or the new one, never a torn file. The previous
checkpoint is kept as ``<name>.prev`` so that a checkpoint found corrupt on load (a bad disk, a copy cut
short) still leaves one to fall back on, and the error says so.

Each payload carries a format version and a SHA-256 of its serialized body, checked on load. A write killed
before its rename leaves its temporary file (``.<name>.<random>.tmp``) behind; the next save of the same
checkpoint removes such leftovers (loading never deletes anything: a reader may run beside a writer).
"""
from __future__ import annotations

import hashlib
import io
import os
import random
import tempfile
from glob import escape as glob_escape
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CheckpointError", "save_checkpoint", "load_checkpoint", "remove_stale_temporaries", "rng_state", "set_rng_state",
]

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint could not be read: missing, truncated, corrupt, or of another format version."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temporaries(path: str | os.PathLike, keep: str | os.PathLike | None = None) -> list[Path]:
    """Delete the temporary files that killed writes of checkpoint ``path`` left in its folder.

    Only files named like this module's temporaries for this checkpoint (``.<name>.*.tmp``) are touched;
    ``keep`` (the write in progress) is spared. Returns the files removed.
    """
    path = Path(path)
    keep = None if keep is None else Path(keep).resolve()
    removed = []
    if not path.parent.is_dir():
        return removed
    for leftover in path.parent.glob(f".{glob_escape(path.name)}.*.tmp"):
        if keep is not None and leftover.resolve() == keep:
            continue
        try:
            leftover.unlink()
            removed.append(leftover)
        except FileNotFoundError:
            pass
    return removed


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically, keeping the previous file as ``<path>.prev``.

    Args:
        state: anything ``torch.save`` accepts (state dicts, RNG states, ints, strings).
        path: target file.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    body = buf.getvalue()
    payload = {"format_version": FORMAT_VERSION, "sha256": hashlib.sha256(body).hexdigest(), "body": body}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    remove_stale_temporaries(path, keep=tmp)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        if path.exists():
            # keep the last good one; os.replace is atomic, so .prev is always a complete file
            os.replace(path, path.with_name(path.name + ".prev"))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: the file is missing, truncated, fails its checksum or has another format version;
            the message names the file and whether a previous checkpoint (``.prev``) is available.
    """
    path = Path(path)
    prev = path.with_name(path.name + ".prev")
    hint = f"; the previous checkpoint {prev} is intact and can be loaded instead" if prev.exists() else ""
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist{hint}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a corrupt file
        # torch's message may advise retrying with weights_only=False, which is wrong here (our payload is
        # plain bytes and always loads with weights_only=True): keep only its first line, never that advice
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        reason = "" if "weights" in first.lower() else f": {first[:200]}"
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated (torch.load failed with "
                              f"{type(err).__name__}{reason}){hint}") from None
    if not isinstance(payload, dict) or "body" not in payload or "sha256" not in payload:
        raise CheckpointError(f"checkpoint {path} is not a deformnet-rl checkpoint (no checksummed body){hint}")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {payload.get('format_version')}, expected {FORMAT_VERSION}"
        )
    body = payload["body"]
    if hashlib.sha256(body).hexdigest() != payload["sha256"]:
        raise CheckpointError(f"checkpoint {path} fails its SHA-256 check (corrupt){hint}")
    # the body is our own pickle (RNG states hold numpy arrays), verified by the checksum above
    return torch.load(io.BytesIO(body), map_location=map_location, weights_only=False)


def rng_state() -> dict[str, Any]:
    """The RNG states of python, numpy and torch, for a checkpoint."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the RNG states saved by :func:`rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
