"""The command lines' shared conventions (minmpc.cliconv): output paths and plain help text."""

from __future__ import annotations

import pytest

from minmpc.cliconv import OutputPathError, output_dir, output_file, plain_text


def test_help_text_drops_sphinx_markup_and_keeps_the_words():
    doc = ("Fly :func:`minmpc.inproc.run_scenario_inproc` and :class:`~minmpc.sim.world.World`; see ``--out``.\n"
           "\n  second paragraph.\n\nthird.")
    assert plain_text(doc) == ("Fly minmpc.inproc.run_scenario_inproc and World; see --out.\n\n  second paragraph.\n"
                               "\nthird.\n")
    assert plain_text(doc, paragraphs=1) == "Fly minmpc.inproc.run_scenario_inproc and World; see --out.\n"
    assert plain_text(None) == "\n"


def test_output_paths_are_made_or_refused_in_one_line(tmp_path):
    d = output_dir(str(tmp_path / "a" / "b"))
    assert d.is_dir()
    f = output_file(str(tmp_path / "c" / "s.csv"))
    assert f.parent.is_dir() and not f.exists()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputPathError, match=r"^--out .*file: exists and is not a directory$"):
        output_dir(str(blocker))
    with pytest.raises(OutputPathError, match=r"file: exists and is not a directory$"):  # (the file's folder)
        output_file(str(blocker / "s.csv"))
    with pytest.raises(OutputPathError, match=r"cannot create the directory \(Not a directory\)$"):
        output_dir(str(blocker / "sub" / "deeper"))
    with pytest.raises(OutputPathError, match=r"^--log .*: is a directory$"):
        output_file(str(d), option="--log")


def test_common_options_are_the_same_words_and_levels():
    import argparse
    import logging

    from minmpc.cliconv import PROGRESS_LOGGERS, add_common_options, configure_logging, log_level

    p = argparse.ArgumentParser()
    add_common_options(p)
    assert log_level(p.parse_args([])) == logging.WARNING
    assert log_level(p.parse_args(["-v"])) == logging.INFO
    assert log_level(p.parse_args(["-vvv"])) == logging.DEBUG  # (at most DEBUG)
    assert log_level(p.parse_args(["--quiet", "-v"])) == logging.WARNING
    assert log_level(p.parse_args(["-v"]), base=logging.INFO) == logging.DEBUG  # minmpc sim logs INFO by default
    assert log_level(p.parse_args(["-q"]), base=logging.INFO) == logging.WARNING
    assert configure_logging(p.parse_args([])) == logging.WARNING
    assert logging.getLogger(PROGRESS_LOGGERS[0]).level == logging.INFO  # progress shown at the default level...
    configure_logging(p.parse_args(["-q"]))
    assert logging.getLogger(PROGRESS_LOGGERS[0]).level == logging.WARNING  # ... and hidden by -q
    sub = argparse.ArgumentParser()
    add_common_options(sub, inherit=True)
    assert vars(sub.parse_args([])) == {}  # leaves a value given before the subcommand alone


def test_exit_codes_epilog_words():
    from minmpc.cliconv import exit_codes_epilog

    assert exit_codes_epilog() == ("Exit codes: 0 success, 1 the run failed (a process died, interrupted), 2 bad\n"
                                   "input (an option, a scenario, a path), one line on stderr.")
    assert " ".join(exit_codes_epilog(0, 3, say={0: "done"}, extra="More.").split()) == (
        "Exit codes: 0 done, 3 the vehicle collided. More.")


def test_messages_named_by_python_fields_get_the_option_name():
    import argparse

    from minmpc.cliconv import delay_ms, in_option_terms

    p = argparse.ArgumentParser()
    for opt in ("--steps", "--nb", "--hours", "--inject-solver-delay-ms"):
        p.add_argument(opt)
    assert in_option_terms(p, "SimSettings.steps must be an int >= 1, got 0") == "--steps must be an int >= 1, got 0"
    assert in_option_terms(p, "SweepSpec.nb: 0 is not in 1..50") == "--nb: 0 is not in 1..50"
    assert in_option_terms(p, "run_soak: hours must be > 0") == "run_soak: hours must be > 0"  # no such field
    rename = {"inject_solver_delay_s": "--inject-solver-delay-ms"}
    assert in_option_terms(p, "SitlOptions.inject_solver_delay_s needs realtime", rename) == (
        "--inject-solver-delay-ms needs realtime")
    assert in_option_terms(p, "SimSettings.link must be udpin") == "SimSettings.link must be udpin"  # no --link here
    assert in_option_terms(p, "[reference].radius_m must be > 0") == "[reference].radius_m must be > 0"
    assert delay_ms("20") == 20.0
    with pytest.raises(argparse.ArgumentTypeError, match=r"^must be in \[0, 1000\] ms, got -5$"):
        delay_ms("-5")
    with pytest.raises(argparse.ArgumentTypeError, match=r"^not a number of ms: 'x'$"):
        delay_ms("x")
