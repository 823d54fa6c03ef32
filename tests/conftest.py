"""Shared test fixtures: where the real Unimal-100 robots are, and skipping when absent;
the torch thread count of every test when ``MODUMORPH_TEST_TORCH_THREADS`` is set; the
benchmark scripts as modules."""

from __future__ import annotations

import os

# Headless rendering on CPU machines: Mesa EGL (Debian: libegl1 libegl-mesa0 libgl1). Must be
# set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
UNIMALS = SHARED / "unimals_100"
F1 = "floor-1409-1-6-01-07-43-16"  # 7 limbs, 10 dof (the published code's worked example)
F3 = "floor-5506-10-1-01-12-44-00"  # 10 limbs, 12 dof: 11 tokens, the maximum
THREADS_VAR = "MODUMORPH_TEST_TORCH_THREADS"
_THREADS = pytest.StashKey[int | None]()


def threads_from_env(environ=os.environ) -> int | None:
    """The torch thread count ``MODUMORPH_TEST_TORCH_THREADS`` asks for; None when unset.

    CI runs the ``numerics`` tests (two computation layouts compared with float32
    tolerances) with 1 and with 2 threads: how torch splits a matrix product or a sum
    between threads can change its last bits, and a test that only passes at one thread
    count would fail on a user's machine with another."""
    value = environ.get(THREADS_VAR, "").strip()
    if not value:
        return None
    if not value.isdigit() or int(value) < 1:
        raise pytest.UsageError(f"{THREADS_VAR}={value!r}: expected a positive thread count")
    return int(value)


# The numerics-sensitive tests that .ci/run runs again with 1 and with 2 torch threads (marker
# `numerics`, added here): each compares two computation layouts of the controllers (per-robot
# cache, rollout stepper, export, padded or permuted tokens, generated vs plain weights) with
# float32 tolerances. One or two cases of each comparison keep those two runs short; README's
# command runs every case. Not here: tests whose code under test picks one thread itself
# (evaluation and training rollouts), which another thread count would not change.
NUMERICS = (
    "tests/policies/test_actor_critic.py::test_log_prob_entropy_and_value",
    "tests/policies/test_attention_paths.py::"
    "test_a_large_batch_explicit_equals_the_fused_attention_of_small_slices",
    "tests/policies/test_cache.py::test_grouped_linear_matches_per_sample_einsum",
    "tests/policies/test_cache.py::test_cache_equals_plain_forward[ft-modumorph]",
    "tests/policies/test_export.py::test_eager_export_matches[ft-modumorph]",
    "tests/policies/test_hypernet.py::test_init_hn_equals_a_plain_model_with_those_weights",
    "tests/policies/test_node_wise.py::test_outputs_depend_on_the_robot_index",
    "tests/policies/test_padding.py::test_padding_changes_no_real_output[True-modumorph-ft]",
    "tests/policies/test_padding.py::test_padding_changes_no_real_output[False-metamorph-star-ft]",
    "tests/policies/test_padding.py::"
    "test_the_encoder_on_real_tokens_alone_equals_the_padded_encoder",
    "tests/policies/test_permutation.py::test_outputs_are_permuted_the_same_way",
    "tests/policies/test_rollout_stepper.py::test_equals_plain_path_across_episode_ends"
    "[ft-modumorph-flags0]",
    "tests/policies/test_rollout_stepper.py::test_a_reused_id_with_another_body_is_recomputed",
    "tests/policies/test_rollout_stepper.py::"
    "test_parameter_changes_and_batch_size_changes_refresh_everything",
)


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by marker
def pytest_collection_modifyitems(config, items) -> None:
    """Marks the NUMERICS tests (a name without ``[...]`` stands for all its cases)."""
    for item in items:
        if item.nodeid in NUMERICS or item.nodeid.split("[")[0] in NUMERICS:
            item.add_marker(pytest.mark.numerics)


def pytest_configure(config) -> None:
    config.stash[_THREADS] = threads_from_env()  # a bad value stops the run at once


def pytest_report_header(config) -> str | None:
    threads = config.stash[_THREADS]
    return None if threads is None else f"torch threads in every test: {threads} ({THREADS_VAR})"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """Sets the thread count for the test body itself, after its fixtures (the controller
    tests' fixture picks one thread), and restores it afterwards. Code under test that sets
    its own count (evaluation and training rollouts use one thread) still does."""
    threads = item.config.stash[_THREADS]
    if threads is None:
        return (yield)
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return (yield)
    finally:
        torch.set_num_threads(before)


def shared_robot(name: str, split: str = "train") -> Path:
    """Path of a real Unimal-100 robot, or skip the test when ../shared is absent."""
    path = UNIMALS / split / "xml" / f"{name}.xml"
    if not path.is_file():
        pytest.skip(f"real Unimal-100 robots not available ({path} is absent)")
    return path


def shared_suite(split: str) -> Path:
    root = UNIMALS / split
    if not (root / "xml").is_dir():
        pytest.skip(f"real Unimal-100 robots not available ({root} is absent)")
    return root


@pytest.fixture
def f1_path() -> Path:
    return shared_robot(F1)


@pytest.fixture
def f3_path() -> Path:
    return shared_robot(F3)
