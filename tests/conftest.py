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
