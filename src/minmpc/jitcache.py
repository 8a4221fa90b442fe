"""Compiled CasADi functions, cached on disk by the hash of their C code.

CasADi's own JIT compiles the generated C again in every process (about 1.3 s
for the RTI linearization).  A service restarted in the middle of a real-time
flight must take over again as fast as it can, and a SITL run starts three
processes, so :func:`compiled` generates the C, looks up a shared library
named by the SHA-256 of (C source, compiler command and version, flags,
CasADi version) and only compiles on a miss.

Cache folder: ``$MINMPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/minmpc/jit``, else
``~/.cache/minmpc/jit``; when none is writable, a per-process scratch folder
that is removed at exit.  Entries are written to a temporary name and renamed
into place, so concurrent processes never load a half-written library.
Compiler: ``$CC`` (default ``gcc``).
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import logging
import os
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

COMPILE_TIMEOUT_S = 120.0
"""A compile that takes longer than this is reported as a failure, not waited for."""

DEFAULT_FLAGS: tuple[str, ...] = ("-O2",)


class JitBuildError(RuntimeError):
    """The C compiler could not build a generated function."""


def cache_directory() -> Path:
    """The folder that holds compiled functions (created if needed)."""
    env = os.environ.get("MINMPC_CACHE_DIR")
    if env:
        candidates = [Path(env)]
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg) if xdg else Path.home() / ".cache"
        candidates = [base / "minmpc" / "jit"]
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            pass
    log.info("no writable cache folder (%s); compiling into a per-process scratch folder",
             ", ".join(str(c) for c in candidates))
    return _scratch_directory()


@functools.cache
def _scratch_directory() -> Path:
    d = tempfile.mkdtemp(prefix="minmpc-jit-")
    atexit.register(shutil.rmtree, d, True)
    return Path(d)


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CC", "gcc"))


@functools.cache
def _compiler_identity(cmd: tuple[str, ...]) -> str:
    try:
        out = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=30.0, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        raise JitBuildError(f"C compiler {' '.join(cmd)!r} not usable ({exc}); set CC or OcpSettings.jit=False") \
            from exc
    return out.stdout.splitlines()[0] if out.stdout else ""


def generate_c(fn: ca.Function) -> str:
    """The C source CasADi generates for ``fn`` (self-contained, no header)."""
    with tempfile.TemporaryDirectory(prefix="minmpc-cg-") as tmp:
        cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        cg.add(fn)
        path = cg.generate(tmp + os.sep)
        return Path(path).read_text()


def compiled(fn: ca.Function, flags: tuple[str, ...] = DEFAULT_FLAGS) -> ca.Function:
    """``fn`` as an external function from a cached shared library (same inputs and outputs)."""
    return ca.external(fn.name(), str(compiled_library(fn.name(), generate_c(fn), flags)))


@functools.cache
def _cpu_identity() -> str:
    """Model and feature flags of this CPU: part of the key of code built with ``-march=native``."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        import platform

        return platform.processor() or platform.machine()
    keep = [ln for ln in lines if ln.startswith(("model name", "flags"))]
    return "\n".join(dict.fromkeys(keep))


def compiled_library(name: str, src: str, flags: tuple[str, ...] = DEFAULT_FLAGS) -> Path:
    """The shared library built from the C source ``src`` (cached by its hash); returns its path."""
    cmd = tuple(_compiler())
    parts = [src, " ".join(cmd), _compiler_identity(cmd), " ".join(flags), str(getattr(ca, "__version__", ""))]
    if any(f.startswith(("-march=native", "-mtune=native", "-mcpu=native")) for f in flags):
        parts.append(_cpu_identity())  # a cache folder shared by several machines must not mix their code
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:24]
    lib = cache_directory() / f"{name}-{key}.so"
    if lib.exists():
        log.debug("%s: cached %s", name, lib)
    else:
        # a progress line (minmpc.cliconv.PROGRESS_LOGGERS: shown by default, hidden by -q): the cold compile
        # is the one silent wait of a first run
        log.info("compiling the RTI solver (%s; first use, ~10 s; cached in %s)", name, lib.parent)
        _compile(src, lib, cmd, flags)
    return lib


def _compile(src: str, lib: Path, cmd: tuple[str, ...], flags: tuple[str, ...]) -> None:
    fd, tmp_so = tempfile.mkstemp(prefix=lib.stem + ".", suffix=".so.tmp", dir=lib.parent)
    os.close(fd)
    c_file = Path(tmp_so).with_suffix(".c")
    try:
        c_file.write_text(src)
        argv = [*cmd, *flags, "-fPIC", "-shared", str(c_file), "-o", tmp_so, "-lm"]
        try:
            res = subprocess.run(argv, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        except subprocess.TimeoutExpired as exc:
            raise JitBuildError(f"compiling {lib.name} took over {COMPILE_TIMEOUT_S:g} s") from exc
        except OSError as exc:
            raise JitBuildError(f"could not run the C compiler {cmd[0]!r}: {exc}") from exc
        if res.returncode != 0:
            raise JitBuildError(f"{' '.join(argv)} failed (exit {res.returncode}): {res.stderr.strip()[-2000:]}")
        os.replace(tmp_so, lib)  # atomic: a concurrent reader sees the old state or the whole library
        log.info("compiled %s", lib)
    finally:
        for leftover in (c_file, Path(tmp_so)):
            leftover.unlink(missing_ok=True)
