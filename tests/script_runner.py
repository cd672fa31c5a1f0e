"""Run one of the project's scripts inside the test process, as ``python scripts/NAME.py ARGS`` would from the
repository root.

A fresh interpreter spends about 8 s (7.6–8.8 s measured) importing torch, torchrl and the recipe before a
script's first line, and the script tests started dozens of them. Here the script runs with ``runpy`` under
``__name__ == "__main__"``, with its own ``sys.argv``, its folder first on ``sys.path``, the repository root as the
working directory, and its stdout and stderr captured. The exit status follows the interpreter's rules:
``SystemExit(None)`` is 0, an integer is itself, and a message is printed to stderr with status 1. Any other
exception is not caught: the test fails with its traceback, as a script that crashed would make it fail.
"""
from __future__ import annotations

import contextlib
import io
import runpy
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(command: list) -> subprocess.CompletedProcess:
    """``command`` as given to ``subprocess.run``: ``[sys.executable, SCRIPT, *ARGS]`` (or without the interpreter);
    SCRIPT relative to the repository root or absolute. Returns a ``CompletedProcess`` with ``returncode``,
    ``stdout`` and ``stderr`` as text."""
    command = [str(c) for c in command]
    if command and command[0] == sys.executable:
        command = command[1:]
    if not command or not command[0].endswith(".py"):
        raise ValueError(f"run_script: expected [python,] SCRIPT.py [ARGS...], got {command!r}")
    script = Path(command[0]) if Path(command[0]).is_absolute() else ROOT / command[0]
    if not script.is_file():
        raise FileNotFoundError(f"run_script: no script at {script}")
    out, err = io.StringIO(), io.StringIO()
    saved_argv, saved_path = sys.argv, list(sys.path)
    sys.argv = [str(script), *command[1:]]
    sys.path.insert(0, str(script.parent))
    code = 0
    try:
        with contextlib.chdir(ROOT), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(str(script), run_name="__main__")
            except SystemExit as stop:
                if stop.code is None or isinstance(stop.code, int):
                    code = stop.code or 0
                else:
                    print(stop.code, file=sys.stderr)
                    code = 1
    finally:
        sys.argv, sys.path[:] = saved_argv, saved_path
    return subprocess.CompletedProcess([sys.executable, str(script), *command[1:]], code, out.getvalue(),
                                       err.getvalue())
