"""Regenerate tests/data/golden_novice_300.npz (run by hand after an intended change).

    python tests/data/regen_golden.py

Stores positions, λ and applied torques of the first 300 steps of helix-novice
(deadline off), the reference that tests/test_golden.py compares against.
"""

import math
from pathlib import Path

import numpy as np

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.sim.scenario import builtin_scenario, load_scenario


def golden_run(steps: int = 300):
    loop = ClosedLoop(load_scenario(builtin_scenario("helix-novice")),
                      RunOptions(steps=steps, deadline_s=math.inf, write_log=False))
    recs = loop.run(None).records
    return (np.array([r.xi[:3] for r in recs]), np.array([r.lam for r in recs]),
            np.array([r.tau_nm for r in recs]))


if __name__ == "__main__":
    pos, lam, tau = golden_run()
    out = Path(__file__).with_name("golden_novice_300.npz")
    np.savez_compressed(out, pos_m=pos, lam=lam, tau_nm=tau)
    print(f"wrote {out}")
