"""Long work says so (issue 16): the first JIT compile logs one line before it starts, and ``telemetry --once``
into a pipe is not cut at 80 columns."""

from __future__ import annotations

import logging

from minmpc import jitcache


def test_a_cold_compile_says_so_before_it_starts(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("MINMPC_CACHE_DIR", str(tmp_path))
    src = "double minmpc_tiny(double x) { return 2.0 * x; }\n"
    with caplog.at_level(logging.INFO, logger="minmpc.jitcache"):
        lib = jitcache.compiled_library("tiny", src)
    msgs = [r.getMessage() for r in caplog.records if r.name == "minmpc.jitcache"]
    assert msgs[0] == f"compiling the RTI solver (tiny; first use, ~10 s; cached in {tmp_path})"
    assert lib.exists() and lib.parent == tmp_path
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="minmpc.jitcache"):
        assert jitcache.compiled_library("tiny", src) == lib  # cached: silent
    assert not [r for r in caplog.records if r.levelno >= logging.INFO]


def test_telemetry_once_into_a_pipe_is_120_columns(monkeypatch):
    from minmpc.dashboard import PIPE_WIDTH, make_console

    monkeypatch.delenv("COLUMNS", raising=False)
    console = make_console()  # pytest's captured stdout is no terminal
    assert not console.is_terminal and console.width == PIPE_WIDTH == 120
    monkeypatch.setenv("COLUMNS", "200")
    assert make_console().width == 200


def test_a_soak_says_how_it_goes_every_progress_period(tmp_path, monkeypatch, caplog):
    """``minmpc soak`` flies ~50 min for its hour: a progress line every PROGRESS_S (60 s; 0.5 s here)."""
    from minmpc import soak

    monkeypatch.setattr(soak, "PROGRESS_S", 0.5)
    with caplog.at_level(logging.INFO, logger="minmpc.soak"):
        r = soak.run_soak(tmp_path / "soak", duration_s=3.0, sample_s=0.2)
    assert r["outcome"] == "completed"
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "minmpc.soak"]
    assert lines, "no progress line"
    assert all(" min of wall time, 3 s simulated to fly in all; service RSS " in m for m in lines), lines
