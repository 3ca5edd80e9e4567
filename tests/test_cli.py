"""The `mars-mbl` entry point itself (`mbl.cli.main`): usage errors are one line and exit 2 as every other
bad input is; help and a normal command are untouched."""

import subprocess
import sys

import pytest


def mars_mbl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mbl.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, text", [
    (["localize", "--no-such-option"], "No such option: --no-such-option"),
    (["localize"], "Missing argument"),
    (["sun", "--lat", "18", "--lon", "east"], "Invalid value for '--lon'"),
    (["no-such-command"], "No such command"),
])
def test_usage_errors_are_one_line_and_exit_2(args, text):
    r = mars_mbl(*args)
    assert r.returncode == 2, r.stderr
    message = (r.stdout + r.stderr).strip()
    assert "\n" not in message and "Traceback" not in message and "╭" not in message, message
    assert message.startswith("error:") and text in message and "--help" in message, message


def test_help_and_a_command_run_as_before():
    assert mars_mbl("sun", "--help").returncode == 0
    r = mars_mbl("sun", "--lat", "18.4", "--lon", "77.45", "--date", "2031-05-10", "--lmst", "15:00")
    assert r.returncode == 0 and "elevation" in r.stdout, r.stdout + r.stderr
    r = mars_mbl()  # no arguments: the help, on stderr as Typer prints it
    assert "Usage: mars-mbl" in r.stdout + r.stderr and "Traceback" not in r.stderr
