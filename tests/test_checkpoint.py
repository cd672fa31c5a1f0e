import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from deformnet_rl.checkpoint import (
    CheckpointError,
    load_checkpoint,
    remove_stale_temporaries,
    rng_state,
    save_checkpoint,
    set_rng_state,
)


def test_checkpoint_roundtrip_restores_tensors_and_rng(tmp_path):
    model = torch.nn.Linear(3, 2)
    state = {"model": model.state_dict(), "epoch": 7, "rng": rng_state()}
    save_checkpoint(state, tmp_path / "ckpt.pt")
    expected = torch.rand(4)
    loaded = load_checkpoint(tmp_path / "ckpt.pt")
    assert loaded["epoch"] == 7
    torch.testing.assert_close(loaded["model"]["weight"], model.weight.detach())
    set_rng_state(loaded["rng"])
    torch.testing.assert_close(torch.rand(4), expected)


def test_checkpoint_keeps_previous_and_reports_corruption(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint({"epoch": 1}, path)
    save_checkpoint({"epoch": 2}, path)
    assert load_checkpoint(path.with_name("ckpt.pt.prev"))["epoch"] == 1
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"corrupt.*previous checkpoint .*ckpt\.pt\.prev is intact"):
        load_checkpoint(path)
    assert load_checkpoint(path.with_name("ckpt.pt.prev"))["epoch"] == 1


def test_checkpoint_detects_flipped_bytes(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint({"w": torch.arange(10_000.0)}, path)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_checkpoint_missing_file_is_named(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_checkpoint_survives_sigkill_during_writes(tmp_path):
    path = tmp_path / "ckpt.pt"
    script = textwrap.dedent(
        f"""
        import torch
        from deformnet_rl.checkpoint import save_checkpoint
        i = 0
        while True:
            save_checkpoint({{"i": i, "w": torch.full((200_000,), float(i))}}, {str(path)!r})
            i += 1
            print(i, flush=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for _ in range(5):  # let a few complete writes land, then kill mid-stream
        proc.stdout.readline()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    state = load_checkpoint(path)
    assert bool((state["w"] == float(state["i"])).all())
    # a killed write may leave its temporary file; the next save removes it, a load never deletes anything
    leftovers = lambda: sorted(p.name for p in tmp_path.glob(".ckpt.pt.*.tmp"))  # noqa: E731
    (tmp_path / ".ckpt.pt.abc123.tmp").write_bytes(b"torn")
    other = tmp_path / ".other.pt.abc123.tmp"
    other.write_bytes(b"another checkpoint's write")
    load_checkpoint(path)
    assert ".ckpt.pt.abc123.tmp" in leftovers()
    save_checkpoint({"i": -1}, path)
    assert leftovers() == [] and other.exists()
    assert load_checkpoint(path)["i"] == -1


def test_remove_stale_temporaries_spares_the_write_in_progress(tmp_path):
    path = tmp_path / "run[1].pt"  # glob metacharacters in the name are taken literally
    stale, current = tmp_path / ".run[1].pt.x.tmp", tmp_path / ".run[1].pt.y.tmp"
    stale.write_bytes(b""), current.write_bytes(b"")
    assert remove_stale_temporaries(path, keep=current) == [stale]
    assert current.exists() and not stale.exists()
    assert remove_stale_temporaries(tmp_path / "missing" / "c.pt") == []
