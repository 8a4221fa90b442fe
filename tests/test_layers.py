"""The floors of the code import only downward, and the wire layer loads no numerical core.

Floors, bottom to top (a module may import its own floor and those below, never above):

0. ``layout``: :mod:`minmpc.layout`, the state and input layout, the sticks, the rotor factor, no
   numerics;
1. ``wire``: :mod:`minmpc.proto` (dialect, link, frame packing, frames, manual input, schemas);
2. ``core``: the numerical roles in ``src/minmpc`` (model eqs 9-11, OCP, Riccati, pilots, summary);
3. ``world``: :mod:`minmpc.sim` (plant, scenario, world, reference);
4. ``service``: :mod:`minmpc.service` (daemon, controller, blender, GCS protocol, recorder);
5. ``apps``: the applications in ``src/minmpc`` (:data:`APPS`): nothing below imports them.

The import graph is read from the sources with :mod:`ast` (module-level imports and those inside
functions alike), so the test sees what a reader of the tree sees, installed or not.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"minmpc": ROOT / "src" / "minmpc", "minmpc.proto": ROOT / "proto", "minmpc.sim": ROOT / "sim",
            "minmpc.service": ROOT / "service"}
APPS = frozenset({
    "cli", "inproc", "sitl", "sweep", "sweepout", "sweepcli", "soak", "bench", "servicebench", "pilotproc",
    "gcsclient", "__main__", "report", "rundata", "figures", "rerunrec", "rerunscene", "rerunlog", "rerunlive",
    "dashboard", "joystick", "watch",
})
"""The modules of src/minmpc that are applications: command lines and the runs they drive."""
FLOORS = ("layout", "wire", "core", "world", "service", "apps")


def modules() -> dict[str, Path]:
    """Every module of the distribution by its import name."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for f in sorted(folder.glob("*.py")):
            out[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return out


def floor(mod: str) -> str:
    parts = mod.split(".")
    if mod == "minmpc.layout":
        return "layout"
    sub = parts[1] if len(parts) > 1 else ""
    return {"proto": "wire", "sim": "world", "service": "service"}.get(sub, "apps" if sub in APPS else "core")


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """mod -> the modules of the distribution it imports (absolute and relative, at any depth)."""
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.stem == "__init__" else mod.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            edges[mod].update(n for n in names if n in mods and n != mod)
    return edges


def test_the_floor_map_knows_every_module():
    mods = modules()
    assert {"minmpc.layout", "minmpc.proto.link", "minmpc.model", "minmpc.sim.plant", "minmpc.service.daemon",
            "minmpc.cli"} <= set(mods)
    assert floor("minmpc.proto.manual") == "wire" and floor("minmpc.ocp") == "core"
    assert floor("minmpc.sim.world") == "world" and floor("minmpc.sitl") == "apps"
    missing = APPS - {m.split(".", 1)[1] for m in mods if m.count(".") == 1}
    assert not missing, f"APPS names modules that do not exist: {sorted(missing)}"


def test_every_import_goes_down_or_stays_on_its_floor():
    mods = modules()
    up = sorted((a, b) for a, targets in imports(mods).items() for b in targets
                if FLOORS.index(floor(b)) > FLOORS.index(floor(a)))
    assert not up, "imports that go up a floor:\n" + "\n".join(f"  {a} ({floor(a)}) -> {b} ({floor(b)})"
                                                              for a, b in up)


def test_no_import_cycle_between_modules():
    edges = imports(modules())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_checks_see_an_upward_import(tmp_path):
    """The floor check is not vacuous: a wire module importing the controller is reported."""
    mods = modules()
    bad = tmp_path / "bad.py"
    bad.write_text("from minmpc.service.controller import MiSettings\n")
    mods["minmpc.proto.bad"] = bad
    edges = imports(mods)
    assert edges["minmpc.proto.bad"] == {"minmpc.service.controller"}
    assert FLOORS.index(floor("minmpc.service.controller")) > FLOORS.index(floor("minmpc.proto.bad"))


def test_the_light_command_lines_load_no_casadi():
    """``minmpc --help``, the joystick bridge and the telemetry tools start without the numerical core."""
    code = ("import sys\nimport minmpc.cli, minmpc.cliconv, minmpc.joystick, minmpc.watch, minmpc.dashboard\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] == 'casadi')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "", out.stdout


@pytest.mark.parametrize("floor_name", ["layout", "wire"])
def test_the_wire_layer_loads_no_casadi(floor_name):
    """Importing every module of the floor in a fresh interpreter leaves CasADi (and the numerical core) out."""
    names = sorted(m for m in modules() if floor(m) == floor_name)
    code = ("import sys\n" + "".join(f"import {m}\n" for m in names)
            + "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] == 'casadi' "
              "or m in ('minmpc.model', 'minmpc.ocp', 'minmpc.pilot'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert len(names) >= (1 if floor_name == "layout" else 8)
    assert out.stdout.strip() == "", f"{floor_name} loads {out.stdout.strip()}"
