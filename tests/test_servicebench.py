"""src/minmpc/servicebench.py directly (``minmpc bench --service``): a short probe against a real service
process on loopback, the report it formats, and its refusals."""

from __future__ import annotations

import subprocess
import sys

import pytest

from minmpc.proto.link import MavlinkUdp
from minmpc.servicebench import ServiceBenchError, _wait, format_report, run_service_bench
from minmpc.summary import TIMING_SIGNIFICANT_DIGITS

STEPS = 40


@pytest.fixture(scope="module")
def report() -> dict:
    return run_service_bench(steps=STEPS, zenoh=False)


def _ordered(stats: dict, hdr: bool = False) -> bool:
    """median <= p90 <= p99 <= max; ``hdr``: the service's quantiles come from an HDR histogram, each
    within 10^-TIMING_SIGNIFICANT_DIGITS of the exact order statistic while its max is exact, so p99 may
    stand that much above the max."""
    slack = 1 + 10.0 ** -TIMING_SIGNIFICANT_DIGITS if hdr else 1.0
    return 0 <= stats["median"] <= stats["p90"] <= stats["p99"] <= stats["max"] * slack


def test_probe_measures_every_step_it_flew(report):
    assert report["steps"] == STEPS and report["scenario"] == "helix-novice"
    lat = report["manual_control_to_command_ms"]
    assert _ordered(lat) and lat["median"] > 0
    for key in ("service_overhead_ms", "service_overhead_cpu_ms", "service_rti_ms", "service_feedback_ms"):
        assert _ordered(report[key], hdr=True), (key, report[key])
    # what the service commanded the probe's plant: a finite torque within its bound, near hover in 0.6 s
    assert 0 < report["service_torque_abs_max_nm"] <= 0.1285
    assert report["tau_hover_nm"] == pytest.approx(0.0756, abs=1e-4)
    # the latency from MANUAL_CONTROL in to the command out contains the service's feedback phase
    assert lat["median"] >= report["service_feedback_ms"]["median"]


def test_report_has_a_line_per_figure(report):
    text = format_report(report)
    lines = text.splitlines()
    assert lines[0] == f"service probe: {STEPS} lockstep steps of helix-novice (ms)"
    for key in ("manual_control_to_command_ms", "service_overhead_ms", "service_overhead_cpu_ms", "service_rti_ms",
                "service_feedback_ms"):
        (line,) = [x for x in lines if x.split()[:2] == [key, "median"]]
        v = report[key]
        assert f"median {v['median']:.3f}" in line and f"max {v['max']:.3f}" in line
    assert any(x.strip().startswith("service_overhead_ms by kind (median):") for x in lines)


def test_refuses_no_steps():
    with pytest.raises(ValueError, match="steps must be >= 1, got 0"):
        run_service_bench(steps=0)


def test_a_service_that_exits_fails_the_wait_with_its_status_and_log(tmp_path):
    log = tmp_path / "service.log"
    log.write_text("last words of the service\n")
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait(30)
    link = MavlinkUdp("udpin:127.0.0.1:0")
    try:
        with pytest.raises(ServiceBenchError, match=r"(?s)exited with status 3 while the probe waited for "
                                                    r"ATTITUDE of step 7.*last words of the service"):
            _wait(link, lambda m: False, "ATTITUDE of step 7", proc, log)
    finally:
        link.close()
