"""The numerics CI step: the suite's torch-thread switch and ``.ci/run``'s use of it.

Tests that compare two computation layouts (marker ``numerics``) must pass whatever the
thread count, so CI runs them with 1 and with 2 torch threads before README's command.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import NUMERICS, REPO, THREADS_VAR, threads_from_env

PROBE = "tests/test_numerics_ci.py::test_the_test_body_runs_with_the_requested_threads"


def test_the_thread_variable_is_read_strictly():
    assert threads_from_env({}) is None and threads_from_env({THREADS_VAR: " "}) is None
    assert threads_from_env({THREADS_VAR: "2"}) == 2
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(pytest.UsageError, match=f"{THREADS_VAR}='{bad}'"):
            threads_from_env({THREADS_VAR: bad})


@pytest.mark.numerics
def test_the_test_body_runs_with_the_requested_threads():
    threads = threads_from_env()
    if threads is None:
        pytest.skip(f"{THREADS_VAR} is not set (.ci/run sets it for the numerics tests)")
    import torch

    assert torch.get_num_threads() == threads


def _pytest(threads: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, THREADS_VAR: threads}
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)  # fmt: skip


def test_the_variable_sets_the_threads_and_a_bad_value_stops_the_run():
    # 3: a count that neither torch's default here nor a fixture would give by chance
    ok = _pytest("3", "-v", "-m", "numerics", PROBE)  # -v cancels -q: the header shows
    assert ok.returncode == 0 and "1 passed" in ok.stdout, ok.stdout + ok.stderr
    assert f"torch threads in every test: 3 ({THREADS_VAR})" in ok.stdout
    bad = _pytest("zero", PROBE)
    assert bad.returncode == 4 and f"{THREADS_VAR}='zero'" in bad.stderr, bad.stderr


def test_every_listed_numerics_test_exists():
    """A renamed test or case must not drop out of the CI step unnoticed."""
    files = sorted({name.split("::")[0] for name in NUMERICS})
    out = _pytest("", "--collect-only", "-m", "numerics", *files)  # -q (addopts): one id a line
    assert out.returncode == 0, out.stdout + out.stderr
    collected = {line for line in out.stdout.splitlines() if "::" in line}
    for name in NUMERICS:
        assert name in collected or any(c.startswith(name + "[") for c in collected), name


def test_ci_runs_the_numerics_tests_with_one_and_two_threads_before_readmes_command():
    lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    commands = [line for line in lines if line and not line.startswith("#")]
    tests = [i for i, c in enumerate(commands) if "pytest" in c]
    readme = (REPO / "README.md").read_text()
    assert "\npython -m pytest\n" in readme  # README's test command ...
    assert commands[tests[-1]] == "python -m pytest"  # ... is CI's last test command
    numerics = [commands[i] for i in tests[:-1]]
    for threads in (1, 2):
        assert f"{THREADS_VAR}={threads} python -m pytest -m numerics" in numerics
