"""The benchmark against the published model code, run as the script it is: its input errors,
and (when a checkout of the published repository is given in ``MODUMORPH_REFERENCE_DIR``)
that the two models compute the same function with the same trainable parameters, which is
what makes its ratios fair."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

SCRIPT = REPO / "benchmarks" / "bench_reference_model.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=600)  # fmt: skip


def _error_line(proc) -> str:
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_missing_reference_dir_is_one_line_error(tmp_path):
    line = _error_line(_run("--reference-dir", str(tmp_path / "nope")))
    assert "--reference-dir" in line and "not a directory" in line


def test_reference_dir_without_model_code_is_named(tmp_path):
    assert "metamorph/algos/ppo/model.py" in _error_line(_run("--reference-dir", str(tmp_path)))


@pytest.mark.parametrize(("text", "expected"), [('{"dof": 3}', "no integer 'num_limbs'"),
                                                ('{"num_limbs": 12}', "outside 1..12")])  # fmt: skip
def test_bad_robot_metadata_names_the_file(tmp_path, text, expected):
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "r.json").write_text(text)
    line = _error_line(_run("--reference-dir", str(tmp_path), "--robots-dir", str(tmp_path)))
    assert "r.json" in line and expected in line


@pytest.mark.skipif(
    not os.environ.get("MODUMORPH_REFERENCE_DIR"),
    reason="set MODUMORPH_REFERENCE_DIR to a checkout of the published ModuMorph repository",
)
def test_same_function_and_parameters_as_published(tmp_path):
    proc = _run("--reference-dir", os.environ["MODUMORPH_REFERENCE_DIR"], "--minibatch", "16",
                "--rounds", "1", "--warmup", "0", "--precisions", "fp32", "--threads", "1",
                "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    setups = {r["method"]: r for r in rows if r["kind"] == "setup"}
    assert set(setups) == {"metamorph-star", "modumorph"}
    for method, st in setups.items():
        assert st["fp32_close"] and st["fp32_max_abs_diff_log_prob"] < 1e-4
        assert st["params_match"]
        # Only the embedding and decoder the hypernetworks replace are unused.
        unused = st["unused_published"]
        assert all(".limb_embed." in n or ".decoder." in n for n in unused)
        assert bool(unused) == (method == "modumorph")
