"""Shared test fixtures: every test runs on Warp's CPU device unless WICK_TEST_DEVICE says otherwise."""

import os

import pytest

os.environ.setdefault("WICK_TEST_DEVICE", "cpu")


@pytest.fixture(scope="session")
def device():
    import warp as wp

    from wick.pipeline.cli import quiet_warp

    quiet_warp()
    wp.init()
    return os.environ.get("WICK_TEST_DEVICE", "cpu")
