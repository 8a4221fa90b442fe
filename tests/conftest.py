"""Session-wide test isolation."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _jit_cache(tmp_path_factory):
    """Compiled CasADi functions go to a folder of this test session, never the user's cache.

    Set in the environment so that the service, simulator and pilot processes the
    tests start share it (one compile per session instead of one per process).
    """
    old = os.environ.get("MINMPC_CACHE_DIR")
    os.environ["MINMPC_CACHE_DIR"] = str(tmp_path_factory.mktemp("jit-cache"))
    yield
    if old is None:
        os.environ.pop("MINMPC_CACHE_DIR", None)
    else:
        os.environ["MINMPC_CACHE_DIR"] = old


@pytest.fixture(params=["idle", "one-core-hog"])
def machine(request):
    """The machine a real-time test runs on (tests/helpers/load.py): as it is, or every process of the
    test pinned to one core beside a CPU hog that this fixture starts and always stops."""
    from helpers.load import IDLE, on_machine, pinned_machine

    with on_machine(IDLE if request.param == "idle" else pinned_machine()) as m:
        yield m
