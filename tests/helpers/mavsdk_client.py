"""A MAVSDK ground station for tests/test_thirdparty.py, run as its own process.

    python tests/helpers/mavsdk_client.py GCS_PORT [--x X --y Y --z Z] [--manual-s S]

MAVSDK (PyPI ``mavsdk`` 4.x: the native C++ library behind ctypes, no
mavsdk_server, no gRPC port) connects with ``udpout://127.0.0.1:GCS_PORT`` to
the service's ``udpin`` ground-station link and goes through: connection,
parameters (float and bytewise int32 get/set, a rejected set, the full list),
arm, MANUAL_CONTROL with ``start_altitude_control`` (DO_SET_MODE), disarm.

It runs in a process of its own so that the test can bound it with a timeout
and kill it, whatever the C++ library does.  The test steers it through stdin
and stdout, one JSON object per line, each stdout line prefixed with ``@@ ``
(MAVSDK's own log goes to stderr):

* prints ``{"event": "armed", ...}`` after connecting, the parameter work and
  arming, then waits for the line ``go`` (the test starts the simulator: the
  vehicle is only simulated once armed, so that it does not fall disarmed);
* sends the sticks at 20 Hz for ``--manual-s`` seconds once telemetry flows,
  prints ``{"event": "manual_done", ...}`` (the sticks are held by the service)
  and waits for ``disarm`` (the test stops the simulator first, so the
  disarmed vehicle does not fall onto the floor and end the simulator with a
  collision);
* disarms and prints ``{"event": "done", ...}`` with all it measured, then exits 0.

Any failure prints ``{"event": "error", "error": ...}`` and exits 1; the
whole run is bounded by ``--timeout-s``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
import traceback

import mavsdk
from mavsdk import LogLevel, log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

STEP_TIMEOUT_S = 10.0


def emit(obj: dict) -> None:
    sys.stdout.write("@@ " + json.dumps(obj) + "\n")
    sys.stdout.flush()


def _mavsdk_log(level, message, file, line) -> bool:
    sys.stderr.write(f"mavsdk {LogLevel(level).name}: {message} ({file}:{line})\n")
    sys.stderr.flush()
    return True  # not on stdout: that is the protocol channel


async def bounded(coro, what: str, timeout_s: float = STEP_TIMEOUT_S):
    try:
        return await asyncio.wait_for(coro, timeout_s)
    except asyncio.TimeoutError:
        raise RuntimeError(f"{what}: no answer within {timeout_s} s") from None


async def outcome(coro, what: str, timeout_s: float = STEP_TIMEOUT_S) -> str:
    """"SUCCESS", or the name of the result MAVSDK raised (a request the service refuses)."""
    try:
        await bounded(coro, what, timeout_s)
    except mavsdk.MavsdkError as exc:
        return getattr(getattr(exc, "result", None), "name", str(exc))
    return "SUCCESS"


async def timed(coro, what: str):
    t0 = time.perf_counter()
    value = await bounded(coro, what)
    return value, time.perf_counter() - t0


async def read_command(expected: str, timeout_s: float) -> None:
    loop = asyncio.get_running_loop()
    line = await bounded(loop.run_in_executor(None, sys.stdin.readline), f"waiting for {expected!r}", timeout_s)
    if line.strip() != expected:
        raise RuntimeError(f"expected {expected!r} on stdin, got {line!r}")


async def poll_until(get, want, what: str, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while True:
        value = await bounded(get(), what)
        if value == want:
            return time.monotonic()
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what}: still {value!r} after {timeout_s} s (want {want!r})")
        await asyncio.sleep(0.02)


async def session(args) -> dict:
    out: dict = {"mavsdk_python": mavsdk.__version__}
    url = f"udpout://127.0.0.1:{args.port}"
    out["url"] = url
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as m:
        out["mavsdk_core"] = await m.version()
        t0 = time.perf_counter()
        await bounded(m.add_any_connection(url), "add_any_connection")
        system = await bounded(m.first_autopilot(timeout_s=20.0), "first_autopilot", 25.0)
        if system is None:
            raise RuntimeError(f"no autopilot on {url} within 20 s")
        out["connect_s"] = time.perf_counter() - t0
        out["is_connected"] = await system.is_connected()
        out["system_id"] = await system.get_system_id()
        out["component_ids"] = await system.component_ids()
        out["autopilot_type"] = (await system.autopilot_type()).name
        out["vehicle_type"] = (await system.vehicle_type()).name

        param = ParamAsync(system)
        out["MI_R"], out["get_float_s"] = await timed(param.get_param_float("MI_R"), "get MI_R")
        out["MI_NB"], out["get_int_s"] = await timed(param.get_param_int("MI_NB"), "get MI_NB")
        out["COM_RC_LOSS_T"] = await bounded(param.get_param_float("COM_RC_LOSS_T"), "get COM_RC_LOSS_T")
        gets = []
        for _ in range(10):
            gets.append((await timed(param.get_param_float("MI_R"), "get MI_R"))[1])
        out["get_float_median_s"] = statistics.median(gets)
        _, out["set_float_s"] = await timed(param.set_param_float("MI_R", 0.2), "set MI_R")
        out["MI_R_after_set"] = await bounded(param.get_param_float("MI_R"), "get MI_R")
        _, out["set_int_s"] = await timed(param.set_param_int("MI_NB", 12), "set MI_NB")
        out["MI_NB_after_set"] = await bounded(param.get_param_int("MI_NB"), "get MI_NB")
        # a float set of an INT32 parameter (C-cast): applied, and MAVSDK's answer must say so
        out["set_int_as_float"] = await outcome(param.set_param_float("MI_NB", 3.0), "set MI_NB as a float")
        out["MI_NB_after_float_set"] = await bounded(param.get_param_int("MI_NB"), "get MI_NB")
        # Out of range (MI_R in (0, 2]): the service answers with the old value and a STATUSTEXT.
        out["set_out_of_range"] = await outcome(param.set_param_float("MI_R", 5.0), "set MI_R out of range")
        out["MI_R_after_rejected_set"] = await bounded(param.get_param_float("MI_R"), "get MI_R")
        out["get_unknown"] = await outcome(param.get_param_float("NO_SUCH_PARAM"), "get NO_SUCH_PARAM", 15.0)
        t0 = time.perf_counter()
        allp = await bounded(param.get_all_params(), "get_all_params", 15.0)
        out["all_params_s"] = time.perf_counter() - t0
        out["all_params"] = {**{p.name: p.value for p in allp.float_params},
                             **{p.name: p.value for p in allp.int_params}}

        telemetry = TelemetryAsync(system)
        action = ActionAsync(system)
        out["flight_mode"] = (await bounded(telemetry.flight_mode(), "flight_mode")).name
        out["armed_before"] = await telemetry.armed()
        _, out["arm_s"] = await timed(action.arm(), "arm")
        t0 = time.monotonic()
        out["armed_seen_s"] = await poll_until(telemetry.armed, True, "telemetry.armed") - t0
        emit({"event": "armed", **out})

        await read_command("go", 30.0)
        # The simulator is starting: wait for the service's telemetry (it publishes per step).
        t0 = time.monotonic()
        gen = telemetry.subscribe_position_velocity_ned()
        first = await bounded(gen.__anext__(), "first LOCAL_POSITION_NED", 15.0)
        await gen.aclose()
        out["telemetry_after_go_s"] = time.monotonic() - t0
        out["first_position_ned"] = [first.position.north_m, first.position.east_m, first.position.down_m]
        # health from SYS_STATUS (1 Hz while the service flies): the inertial "sensors" are the simulator's
        health_keys = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
                       "is_magnetometer_calibration_ok", "is_armable")
        t_end = time.monotonic() + 5.0
        while True:
            h = await bounded(telemetry.health(), "health")
            out["health"] = {k: bool(getattr(h, k)) for k in health_keys}
            if all(out["health"].values()) or time.monotonic() > t_end:
                break
            await asyncio.sleep(0.2)

        manual = ManualControlAsync(system)
        sent = 0

        async def sticks_for(seconds: float) -> None:
            nonlocal sent
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                await bounded(manual.set_manual_control_input(args.x, args.y, args.z, 0.0), "manual input")
                sent += 1
                await asyncio.sleep(0.05)

        await sticks_for(0.5)  # MAVSDK: "requires manual control input to be sent regularly already"
        out["start_altitude_control"] = (await bounded(manual.start_altitude_control(),
                                                       "start_altitude_control")).name
        await sticks_for(args.manual_s)
        out["manual_sent"] = sent
        pv = await bounded(telemetry.position_velocity_ned(), "position_velocity_ned")
        att = await bounded(telemetry.attitude_euler(), "attitude_euler")
        out["last_position_ned"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
        out["last_attitude_deg"] = [att.roll_deg, att.pitch_deg, att.yaw_deg]
        emit({"event": "manual_done", "manual_sent": sent})

        await read_command("disarm", 30.0)
        _, out["disarm_s"] = await timed(action.disarm(), "disarm")
        t0 = time.monotonic()
        out["disarmed_seen_s"] = await poll_until(telemetry.armed, False, "telemetry.armed") - t0
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("port", type=int)
    ap.add_argument("--x", type=float, default=0.1, help="pitch stick, -1..1")
    ap.add_argument("--y", type=float, default=-0.2, help="roll stick, -1..1")
    ap.add_argument("--z", type=float, default=0.53, help="thrust, 0..1")
    ap.add_argument("--manual-s", type=float, default=2.0)
    ap.add_argument("--timeout-s", type=float, default=50.0)
    args = ap.parse_args()
    log_subscribe(_mavsdk_log)
    try:
        out = asyncio.run(asyncio.wait_for(session(args), args.timeout_s))
    except BaseException as exc:  # noqa: BLE001 - reported to the test, which fails on it
        traceback.print_exc()
        emit({"event": "error", "error": f"{type(exc).__name__}: {exc}"})
        sys.stdout.flush()
        os._exit(1)  # a blocked executor thread (stdin, a C call) must not keep us alive
    emit({"event": "done", **out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
