"""The closed loop against a stored golden run (tests/data/golden_novice_300.npz)."""

import importlib.util
from pathlib import Path

import numpy as np

DATA = Path(__file__).with_name("data")


def test_novice_run_matches_the_golden_run():
    spec = importlib.util.spec_from_file_location("regen_golden", DATA / "regen_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pos, lam, tau = mod.golden_run()
    gold = np.load(DATA / "golden_novice_300.npz")
    dpos = float(np.abs(pos - gold["pos_m"]).max())
    dlam = float(np.abs(lam - gold["lam"]).max())
    dtau = float(np.abs(tau - gold["tau_nm"]).max())
    print(f"golden run: max |Δp| = {dpos:.3e} m, max |Δλ| = {dlam:.3e}, max |Δτ| = {dtau:.3e} N·m")
    # Same wheel, same JIT code: bit-identical here.  Another compiler or libm
    # may move the QP's interior-point path within its 1e-6 (scaled) tolerance;
    # 1e-6 m / 1e-6 / 1e-7 N·m still catch any change of the model, cost or loop.
    assert dpos < 1e-6
    assert dlam < 1e-6
    assert dtau < 1e-7
