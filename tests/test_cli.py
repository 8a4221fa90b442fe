"""The ``minmpc`` command line, run as a real process."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from minmpc.cli import build_parser, main


def _minmpc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "minmpc", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_help_explains_units_and_defaults(capsys):
    with pytest.raises(SystemExit) as e:
        main(["scenario", "run", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "15 ms" in out and "--no-blend" in out and "λ = 1 − 1e-4" in out
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    out = capsys.readouterr().out
    assert "default 1333" in out and "ms" in out


def test_scenario_run_json_summary(tmp_path):
    out = tmp_path / "run"
    p = _minmpc("scenario", "run", "helix-novice", "--inproc", "--out", str(out), "--json", "--steps", "40",
                "--no-deadline", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["steps"] == 40 and s["pilot"] == "novice" and s["outcome"] == "completed"
    assert json.loads((out / "summary.json").read_text()) == s
    assert (out / "log.mcap").stat().st_size > 0
    # CSV export of the same run
    e = _minmpc("log", "export", str(out), "--csv", cwd=tmp_path)
    assert e.returncode == 0, e.stderr
    assert len((out / "steps.csv").read_text().splitlines()) == 41


def test_bad_scenario_file_names_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    src = (Path(__file__).parents[1] / "sim" / "scenarios" / "helix-novice.toml").read_text()
    bad.write_text(src.replace("radius_m = 1.0", "radius_m = -1.0", 1))
    p = _minmpc("scenario", "run", str(bad), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert p.returncode == 2
    assert "[reference].radius_m must be > 0" in p.stderr
    assert not (tmp_path / "o" / "summary.json").exists()


def test_bad_fault_injection_is_one_line_and_exit_2(tmp_path):
    p = _minmpc("scenario", "run", "helix-novice", "--steps", "2", "--no-report", "--inject-solver-delay-ms", "-5",
                "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1] == ("minmpc scenario run: error: argument --inject-solver-delay-ms: "
                                                 "must be in [0, 1000] ms, got -5")
    assert "Traceback" not in p.stderr and not (tmp_path / "o" / "summary.json").exists()


def test_fault_injection_reaches_a_real_time_sitl_service(tmp_path):
    """``--inject-solver-delay-ms`` with ``--sitl --realtime`` slows the service's solver: 20 ms against the
    15 ms deadline makes every step flown an overrun, counted in the summary with the late stage flown; with
    ``--latency-compensation`` those steps are solved from the predicted state instead (``latency_compensated``)."""
    out = tmp_path / "rt"
    p = _minmpc("scenario", "run", "helix-experienced", "--sitl", "--realtime", "--steps", "120", "--json",
                "--no-report", "--inject-solver-delay-ms", "20", "--out", str(out), cwd=tmp_path)
    assert p.returncode in (0, 3), p.stderr[-3000:]  # completed, or collided (exit 3, as minmpc sim)
    s = json.loads(p.stdout)
    assert s["steps"] > 0 and s["overruns"] >= s["steps"] and s["late_stage_max"] >= 1, s
    assert s["latency_compensated"] == 0  # (off by default)
    assert "against the 15.0 ms deadline: its plan flies from stage" in (out / "service.log").read_text()


def test_fault_injection_in_lockstep_sitl_is_refused(tmp_path):
    """A lockstep service has no deadline: a slower solver there would change nothing but the wall time,
    so the option is refused before any process starts (one line, exit 2)."""
    p = _minmpc("scenario", "run", "helix-novice", "--sitl", "--inject-solver-delay-ms", "20", "--no-report",
                "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == ["minmpc: --inject-solver-delay-ms needs realtime (--realtime): a "
                                             "lockstep service has no deadline, so a slower solver would only slow "
                                             "the run"]
    assert not (tmp_path / "o").exists()


def test_missing_scenario_is_reported(tmp_path):
    p = _minmpc("scenario", "run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert p.returncode == 2 and "not found" in p.stderr


def test_bench_reports_the_figures(tmp_path):
    p = _minmpc("bench", "--steps", "30", "--json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert (r["N"], r["nx"], r["nu"], r["steps"]) == (50, 16, 4, 30)
    for key in ("rti_ms", "prep_ms", "feedback_ms"):
        assert set(r[key]) == {"median", "p90", "p99", "max"}
        assert 0 < r[key]["median"] <= r[key]["p90"] <= r[key]["p99"] <= r[key]["max"]
    for key in ("linearization_reference_blender", "factorization", "qp", "python_in_feedback"):
        assert 0 < r["split_ms"][key]["median"] <= r["split_ms"][key]["max"]
    # helix-novice never reaches a bound: every step is the Riccati fast path, none needs HPIPM
    assert r["fast_path_share"] == 1.0 and r["hpipm_steps"] == 0 and r["cpu"]
    # the second run (HPIPM every step) iterates; the ratio of the medians is reported
    assert r["hpipm_only"]["qp_iter_mean"] >= 1 and r["speedup_vs_hpipm_median"] > 0
    # bounded and unbounded steps apart; acados only as a labelled past measurement
    assert r["unbounded"]["steps"] == 30 and r["bounded"]["steps"] == 0 and "targets" not in r
    assert "not this run" in r["acados_past_measurement"]["note"] and "acados_ms" not in r


def test_service_bench_probes_a_real_service(tmp_path):
    """`minmpc bench --service`: a service process, timed from a loopback probe (sim + pilot) over 120 steps."""
    p = _minmpc("bench", "--service", "--steps", "120", "--json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["steps"] == 120
    for key in ("manual_control_to_command_ms", "service_overhead_ms", "service_overhead_cpu_ms", "service_rti_ms",
                "service_feedback_ms"):
        v = r[key]
        assert 0 < v["median"] <= v["p90"] <= v["p99"] <= v["max"], key
    split = r["service_overhead_split_ms"]
    assert set(split) == {"mavlink", "zenoh", "log", "record", "other"}
    assert all(split[k]["median"] > 0 for k in ("mavlink", "zenoh", "log", "record"))  # each ran every step
    # the parts are pieces of one step's overhead: none can have a larger median than the whole's p99
    assert all(v["median"] <= r["service_overhead_ms"]["p99"] for v in split.values())
    # the latency contains the service's feedback phase, so it cannot be shorter than its median
    assert r["manual_control_to_command_ms"]["median"] > r["service_feedback_ms"]["median"]
    assert r["service_qp_iter"]["max"] == 0  # the emulated novice never drives a bound: Riccati on every step


def test_scenario_list_names_the_shipped_files(capsys):
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("helix-novice", "helix-experienced", "helix-replay"):
        assert name in out


def test_steps_must_be_positive():
    with pytest.raises(SystemExit) as e:
        main(["bench", "--steps", "0"])
    assert e.value.code == 2
    assert build_parser().prog == "minmpc"


@pytest.mark.parametrize("out,why", [
    ("/dev/null", "exists and is not a directory"),
    ("{file}/sub", r"cannot create the directory \(Not a directory\)"),
    ("/proc/minmpc-no/such", r"cannot create the directory \(No such file or directory\)"),
])
def test_an_unwritable_out_is_one_line_and_exit_2(tmp_path, capsys, out, why):
    """No traceback for an --out that cannot be a directory: one line naming the option, exit 2, nothing run."""
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    out = out.format(file=blocker)
    assert main(["scenario", "run", "helix-novice", "--out", out, "--steps", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"minmpc: --out {out}: ")
    assert re.search(why, err), err


def test_version_and_verbose_on_either_side_of_the_subcommand(capsys):
    from minmpc import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"minmpc {__version__}"
    a = build_parser().parse_args(["-v", "scenario", "list"])
    b = build_parser().parse_args(["scenario", "list", "-vv"])
    c = build_parser().parse_args(["scenario", "list"])
    assert (a.verbose, b.verbose, c.verbose) == (1, 2, 0)


def test_an_unknown_scenario_name_lists_the_built_in_ones(tmp_path, capsys):
    assert main(["scenario", "run", "helix-nope", "--out", str(tmp_path / "o"), "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert "helix-nope: scenario file not found (nor a built-in scenario: " in err and "helix-novice" in err
    assert main(["bench", "--scenario", str(tmp_path / "none.toml"), "--steps", "5"]) == 2
    assert "none.toml: scenario file not found" in capsys.readouterr().err


# ------------------------------------------------------------- one set of conventions (issue 16)

HELP_COMMANDS = [["scenario", "run"], ["scenario", "list"], ["bench"], ["log", "export"], ["log", "sticks"],
                 ["sim"], ["service"], ["pilot"], ["watch"], ["telemetry"], ["joystick"], ["rerun"], ["report"],
                 ["soak"], ["sweep"]]


@pytest.mark.parametrize("cmd", HELP_COMMANDS, ids=" ".join)
def test_every_subcommand_has_the_common_options_and_states_its_exit_codes(cmd, capsys):
    try:
        code = main([*cmd, "--help"])  # (minmpc sweep returns argparse's code instead of exiting)
    except SystemExit as e:
        code = e.code
    assert code == 0
    out = capsys.readouterr().out
    assert "-v, --verbose" in out and "-q, --quiet" in out and "warnings and errors only, no progress lines" in out
    codes = " ".join(out.split("Exit codes: ", 1)[1].split())  # the epilog, unwrapped
    assert codes.startswith("0 ") and " 2 bad input" in codes, codes
    assert ":func:`" not in out and "``" not in out


def test_scenario_run_states_collision_as_3(capsys):
    with pytest.raises(SystemExit):
        main(["scenario", "run", "--help"])
    codes = " ".join(capsys.readouterr().out.split("Exit codes: ", 1)[1].split())
    assert codes == ("0 the run completed, 1 interrupted, or (--sitl) a process failed or the run timed out, "
                     "2 bad input (an option, a scenario, a path), one line on stderr, 3 the vehicle collided.")


def test_common_options_before_a_process_command_reach_it(tmp_path, capsys):
    """``minmpc -v report DIR`` is ``minmpc report -v DIR``; -q/-v after ``scenario run`` parse too."""
    assert main(["-v", "report", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"minmpc report: {tmp_path / 'none'}: no such run directory"
    assert main(["-q", "-vv", "report", str(tmp_path / "none")]) == 2
    a = build_parser().parse_args(["scenario", "run", "helix-novice", "--out", "o", "-v", "-q"])
    assert (a.verbose, a.quiet) == (1, True)
    b = build_parser().parse_args(["-q", "bench"])
    assert (b.verbose, b.quiet) == (0, True)


def test_the_scenario_by_either_spelling(tmp_path, capsys):
    a = build_parser().parse_args(["scenario", "run", "--scenario", "helix-novice", "--out", "o"])
    b = build_parser().parse_args(["scenario", "run", "helix-novice", "--out", "o"])
    assert (a.scenario, a.scenario_option, b.scenario, b.scenario_option) == (None, "helix-novice", "helix-novice",
                                                                               None)
    with pytest.raises(SystemExit) as e:
        main(["scenario", "run", "helix-novice", "--scenario", "helix-experienced", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "minmpc scenario run: error: the scenario is given twice and differs: 'helix-novice' and --scenario "
        "'helix-experienced'")
    with pytest.raises(SystemExit) as e:
        main(["sim", "--link", "udpin:127.0.0.1:0"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "minmpc sim: error: a scenario is needed: SCENARIO or --scenario SCENARIO (see 'minmpc scenario list')")
    # the same value twice is no conflict; bench's default stays helix-novice
    assert main(["scenario", "run", "helix-nope", "--scenario", "helix-nope", "--out", str(tmp_path / "o")]) == 2
    assert "helix-nope: scenario file not found" in capsys.readouterr().err
    args = build_parser().parse_args(["bench"])
    from minmpc.cliconv import scenario_argument

    assert scenario_argument(args.parser, args) == "helix-novice"


def test_sim_bad_input_is_one_plain_line_in_option_terms(tmp_path):
    """Not a timestamped log line naming SimSettings: 'minmpc sim: --option ...' and exit 2."""
    p = _minmpc("sim", "helix-novice", "--link", "udpout:127.0.0.1:5", "-q", cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.splitlines() == ["minmpc sim: --link must be a udpin URL (the simulator binds its port), got "
                                     "'udpout:127.0.0.1:5'"]
    p = _minmpc("sim", "--scenario", "helix-novice", "--link", "udpin:127.0.0.1:0", "--steps", "0", cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.splitlines()[-1] == "minmpc sim: --steps must be an int >= 1 or None, got 0"


def _drop_scenario(tmp_path: Path) -> Path:
    """helix-replay with sticks at zero thrust: with --no-blend the vehicle falls to the floor in ~0.4 s."""
    (tmp_path / "drop-sticks.csv").write_text("t_s,roll,pitch,thrust\n0.0,0.0,0.0,0.0\n30.0,0.0,0.0,0.0\n")
    src = (Path(__file__).parents[1] / "sim" / "scenarios" / "helix-replay.toml").read_text()
    path = tmp_path / "drop.toml"
    path.write_text(re.sub(r'(?m)^replay_file = .*$', 'replay_file = "drop-sticks.csv"', src))
    return path


@pytest.mark.parametrize("mode", [[], ["--sitl"]], ids=["inproc", "sitl"])
def test_a_collision_exits_3_in_both_modes(tmp_path, mode):
    """scenario run says a collision as minmpc sim does: exit 3 (other failed runs: 1)."""
    out = tmp_path / "o"
    p = _minmpc("scenario", "run", str(_drop_scenario(tmp_path)), *mode, "--no-blend", "--steps", "200",
                "--no-deadline", "--no-report", "--json", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 3, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert s["outcome"] == "collision" and s["collided"] and s["steps"] < 60, s["steps"]


def test_no_op_flags_are_accepted_and_say_so(capsys):
    with pytest.raises(SystemExit):
        main(["log", "export", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "CSV output: the default and only format, so the flag changes nothing" in out
    with pytest.raises(SystemExit):
        main(["scenario", "run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "the default, so the flag changes nothing (kept for scripts that spell it out)" in out


@pytest.mark.parametrize("argv,line", [
    (["--duration-s", "0"], "minmpc soak: --duration-s must be a positive number of seconds, got 0"),
    (["--sample-s", "-1"], "minmpc soak: --sample-s must be a positive number of seconds, got -1"),
    (["helix-nope"], "minmpc soak: "),
])
def test_soak_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, line):
    """Was exit 1 with 'run_soak: duration_s and sample_s must be positive'."""
    assert main(["soak", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(line) and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_sweep_bad_input_names_the_option_not_the_spec_field(tmp_path, capsys):
    assert main(["sweep", "--out", str(tmp_path / "o"), "--nb", "0,5"]) == 2
    assert capsys.readouterr().err.splitlines() == ["minmpc sweep: --nb: every N_b must be an integer in 1..N=50, "
                                                    "got 0"]
    assert main(["sweep", "--out", str(tmp_path / "o"), "--safety-modes", "tube,tube"]) == 2
    assert capsys.readouterr().err.splitlines() == ["minmpc sweep: --safety-modes has duplicates: ('tube', 'tube')"]
