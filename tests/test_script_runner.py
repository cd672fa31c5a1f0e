"""``tests/script_runner.py`` gives what ``python SCRIPT ARGS`` would: the exit status, stdout and stderr."""
import os
import subprocess
import sys

import pytest
from script_runner import ROOT, run_script

SCRIPT = '''
import argparse, os, sys
parser = argparse.ArgumentParser()
parser.add_argument("--mode", choices=["ok", "message", "code", "crash"], required=True)
args = parser.parse_args()
print("argv", sys.argv[1:], "cwd", os.getcwd())
print("to stderr", file=sys.stderr)
if args.mode == "message":
    raise SystemExit("the script's message")
if args.mode == "code":
    sys.exit(3)
if args.mode == "crash":
    raise RuntimeError("a crash")
'''


@pytest.mark.parametrize("mode, code", [("ok", 0), ("message", 1), ("code", 3), ("--bad", 2)])
def test_status_and_output_match_a_fresh_interpreter(tmp_path, mode, code):
    script = tmp_path / "probe.py"
    script.write_text(SCRIPT)
    args = ["--mode", mode] if mode != "--bad" else ["--mode", "nope"]
    cwd, argv = os.getcwd(), list(sys.argv)
    mine = run_script([sys.executable, script, *args])
    real = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, cwd=ROOT)
    assert mine.returncode == real.returncode == code
    assert mine.stdout == real.stdout
    assert mine.stderr.strip() == real.stderr.strip()
    assert os.getcwd() == cwd and sys.argv == argv  # the test's own working directory and argv come back


def test_a_crash_raises_in_the_test_and_a_missing_script_is_named(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(SCRIPT)
    cwd, argv = os.getcwd(), list(sys.argv)
    with pytest.raises(RuntimeError, match="a crash"):
        run_script([script, "--mode", "crash"])
    assert os.getcwd() == cwd and sys.argv == argv
    with pytest.raises(FileNotFoundError, match="no script at"):
        run_script(["scripts/none.py"])
    with pytest.raises(ValueError, match=r"expected \[python,\] SCRIPT.py"):
        run_script([sys.executable, "-c", "print(1)"])
