"""Writes bounds-stick-sticks.csv: full-stick steps and reversals for sim/scenarios/bounds-stick-steps.toml.

A pilot that slams the sticks: 0.45 s holds at full roll or pitch (±1 of 25°), each followed at
once by the opposite full stick (a reversal), then a thrust step to 0.95 or 0.15 of
4 C_T (0.09 kHz)²; between manoeuvres 0.3 s near hover.  The holds are short so that the
vehicle stays near the tube and λ stays high: the MI controller then follows sticks that
saturate the rotor torques and speeds, which is what the bounded-QP benchmark needs.
Sampled at 15 ms, 20 s; run `python3 make_bounds_sticks.py` in this folder to regenerate.
"""

import csv
from pathlib import Path

DT = 0.015
HOVER = 0.53  # thrust stick at hover (the replayed experienced file holds 0.530)
MANOEUVRES = [  # (roll, pitch, thrust) held for 0.45 s each
    (1.0, 0.0, HOVER), (-1.0, 0.0, HOVER),
    (0.0, 1.0, HOVER), (0.0, -1.0, HOVER),
    (0.0, 0.0, 0.95), (0.0, 0.0, 0.15),
    (1.0, 1.0, 0.9), (-1.0, -1.0, 0.2),
    (-1.0, 1.0, HOVER), (1.0, -1.0, HOVER),
]


def sticks(duration_s: float = 20.0) -> list[tuple[float, float, float, float]]:
    seq: list[tuple[float, float, float, float]] = []
    plan: list[tuple[float, tuple[float, float, float]]] = [(1.0, (0.0, 0.0, HOVER))]  # settle first
    while sum(d for d, _ in plan) < duration_s:
        for k in range(0, len(MANOEUVRES), 2):
            plan += [(0.45, MANOEUVRES[k]), (0.45, MANOEUVRES[k + 1]), (0.3, (0.0, 0.0, HOVER))]
    t, edge = 0.0, 0.0
    for dur, cmd in plan:
        edge += dur
        while t < edge - 1e-9 and t < duration_s + 1e-9:
            seq.append((round(t, 6), *cmd))
            t += DT
    return seq


if __name__ == "__main__":
    out = Path(__file__).with_name("bounds-stick-sticks.csv")
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "roll", "pitch", "thrust"])
        for row in sticks():
            w.writerow([repr(float(v)) for v in row])
