"""Records aggressive-mavsdk-sticks.csv for sim/scenarios/aggressive-mavsdk.toml through the real
ground-station path: MAVSDK's ManualControl streams an aggressive stick pattern at 50 Hz to a real-time
``minmpc service``, arming while the sticks already stream; the file is what the service received.

Not a human.  The pattern is seeded (SEED): segments of 0.2-0.7 s, each aiming roll and pitch at full
stick (60 %, often reversing the last one) or anywhere in [-1, 1], thrust jabs to 0.85-1.0 or
0.10-0.25 of 4 C_T Ω̄² (30 %) or near hover, one segment in five a rest at hover; between targets the
sticks slew at most full range in 60 ms, a thumb's flick.  Run from the repository root, with the
test extras installed (``pip install ".[test]"``: MAVSDK 4.x):

    python3 sim/scenarios/record_aggressive_sticks.py [--out RUN_DIR]

It starts ``minmpc sim bounds-stick-steps --realtime`` and ``minmpc service --scenario
bounds-stick-steps`` (no ``--arm``: the ground station arms) on free 127.0.0.1 ports; MAVSDK connects
to the service's ground-station port, streams hover sticks for 1 s, arms (the simulator's clock starts
at the first armed command) and flies the pattern until the simulator finishes its 20 s.  What the
service received goes through the wire as MANUAL_CONTROL (1/1000 of full stick), is sampled by the
15 ms control loop (the newest input at each step, the 50 Hz stream's jitter included) and logged;
``minmpc log sticks RUN_DIR`` turns those pilot inputs into the stick file written beside this script.
Exits 1 if the recorded flight did not complete (a collision leaves a short file; nothing is written).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCENARIO = HERE / "bounds-stick-steps.toml"  # the world and reference of aggressive-mavsdk.toml
OUT_CSV = HERE / "aggressive-mavsdk-sticks.csv"
SEED = 13
RATE_HZ = 50.0
HOVER = 0.53  # thrust stick at hover (m g / (4 C_T Ω̄²) = 0.529)
SLEW_PER_S = 1.0 / 0.06  # full range in 60 ms
PRE_ARM_S = 1.0
P_REST, P_FULL, P_REVERSE, P_JAB = 0.2, 0.6, 0.5, 0.3  # a segment's chances: rest; per axis full stick, reversed
SEGMENT_S = (0.2, 0.7)  # a segment's duration, uniform, s


def pattern(duration_s: float, seed: int = SEED) -> list[tuple[float, float, float, float]]:
    """The target segments: (t_start_s, roll, pitch, thrust), roll/pitch in [-1, 1], thrust in [0, 1]."""
    rng = np.random.default_rng(seed)
    segs, t, last = [(0.0, 0.0, 0.0, HOVER)], 1.0, [1.0, 1.0]
    while t < duration_s:
        if rng.random() < P_REST:
            segs.append((t, 0.0, 0.0, HOVER))
        else:
            axes = []
            for i in range(2):
                if rng.random() < P_FULL:
                    sign = -last[i] if rng.random() < P_REVERSE else float(rng.choice([-1.0, 1.0]))
                    last[i] = sign
                    axes.append(sign)
                else:
                    axes.append(float(rng.uniform(-1.0, 1.0)))
            u = rng.random()
            thrust = float(rng.uniform(0.85, 1.0) if u < P_JAB / 2 else rng.uniform(0.10, 0.25) if u < P_JAB
                           else rng.uniform(0.45, 0.62))
            segs.append((t, axes[0], axes[1], thrust))
        t += float(rng.uniform(*SEGMENT_S))
    return segs


class Sticks:
    """The stick position at a time (s from arming), slewing towards each segment's target."""

    def __init__(self, segs: list[tuple[float, float, float, float]]) -> None:
        self.segs = segs
        self.pos = np.array(segs[0][1:])
        self.t_last: float | None = None

    def at(self, t_s: float) -> np.ndarray:
        target = np.array(self.segs[0][1:])
        for seg in self.segs:
            if seg[0] <= t_s:
                target = np.array(seg[1:])
        if self.t_last is not None:
            step = SLEW_PER_S * max(t_s - self.t_last, 0.0)
            self.pos = self.pos + np.clip(target - self.pos, -step, step)
        self.t_last = t_s
        return self.pos


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def fly(gcs_port: int, duration_s: float, service: subprocess.Popen) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.manual_control import ManualControlAsync

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as m:
        await asyncio.wait_for(m.add_any_connection(f"udpout://127.0.0.1:{gcs_port}"), 10.0)
        system = await asyncio.wait_for(m.first_autopilot(timeout_s=20.0), 25.0)
        if system is None:
            raise RuntimeError("no autopilot within 20 s")
        manual, action = ManualControlAsync(system), ActionAsync(system)
        sticks = Sticks(pattern(duration_s))
        sent, t0 = 0, time.monotonic()
        t_arm: float | None = None
        arming = None
        period = 1.0 / RATE_HZ
        next_t = t0
        while service.poll() is None and time.monotonic() - t0 < PRE_ARM_S + duration_s + 10.0:
            now = time.monotonic()
            if t_arm is None and arming is None and now - t0 >= PRE_ARM_S:
                arming = asyncio.ensure_future(action.arm())  # the sticks keep streaming while it is acked
                t_arm = now
            roll, pitch, thrust = sticks.at(now - t_arm) if t_arm is not None else (0.0, 0.0, HOVER)
            # MAVSDK: x pitch, y roll, z thrust in [0, 1]; MANUAL_CONTROL carries them as 1/1000 integers
            await manual.set_manual_control_input(float(pitch), float(roll), float(thrust), 0.0)
            sent += 1
            next_t += period
            await asyncio.sleep(max(next_t - time.monotonic(), 0.0))
        if arming is not None:
            await asyncio.wait_for(arming, 5.0)
        return {"manual_sent": sent, "stream_s": time.monotonic() - t0, "armed_after_s": PRE_ARM_S}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="the recorded run's directory (default: a new temporary one)")
    ap.add_argument("--csv", default=str(OUT_CSV), help=f"the stick file to write (default {OUT_CSV.name} here)")
    ap.add_argument("--steps", type=int, default=None,
                    help="fly this many 15 ms steps instead of the scenario's 20 s (the tests' short flight)")
    args = ap.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        ap.error("--steps must be >= 1")
    duration_s = 20.0 if args.steps is None else args.steps * 0.015
    steps_arg = [] if args.steps is None else ["--steps", str(args.steps)]
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="aggressive-mavsdk-"))
    out.mkdir(parents=True, exist_ok=True)
    sim_port, gcs_port = free_port(), free_port()
    py = [sys.executable, "-m", "minmpc"]
    procs = []
    with (out / "sim.log").open("w") as sim_log, (out / "service.log").open("w") as svc_log:
        procs.append(subprocess.Popen([*py, "sim", str(SCENARIO), "--link", f"udpin:127.0.0.1:{sim_port}",
                                       "--realtime", *steps_arg, "-v"], stdout=sim_log, stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([*py, "service", "--scenario", str(SCENARIO), "--gcs",
                                       f"udpin:127.0.0.1:{gcs_port}", "--sim", f"udpout:127.0.0.1:{sim_port}",
                                       "--exit-with-sim", "--out", str(out), "--no-zenoh", "-v"],
                                      stdout=svc_log, stderr=subprocess.STDOUT))
        try:
            stats = asyncio.run(fly(gcs_port, duration_s, procs[1]))
            rc = procs[1].wait(60)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    summary = json.loads((out / "summary.json").read_text())
    print(json.dumps({"run": str(out), "service_exit": rc, **stats, **{k: summary[k] for k in (
        "outcome", "steps", "max_deviation_m", "fraction_outside_tube", "lambda_mean", "overruns")},
        "bounds": summary["bounds"]}, indent=2))
    if summary["outcome"] != "completed" or rc != 0:
        print(f"the recorded flight did not complete ({summary['outcome']}); {args.csv} not written",
              file=sys.stderr)
        return 1
    subprocess.run([*py, "log", "sticks", str(out), "--out", args.csv], check=True)
    return 0 if math.isfinite(summary["max_deviation_m"]) else 1


if __name__ == "__main__":
    sys.exit(main())
