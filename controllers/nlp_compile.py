"""Compiled NLP functions for the CasADi back end: C code built once per machine, cached.

IPOPT spends about half of a solve in CasADi's evaluation of the NLP functions
(objective, constraints, their gradient and Jacobian, the Lagrangian's
Hessian). Interpreted, each evaluation walks the expression graph; as C code
compiled with the system compiler they run several times faster (bench_mpc,
2-core host: median solve 80 -> 54 ms at ``-O1``; ``-O0`` 63 ms, ``-O2``
46 ms but 49 s to compile instead of 22 s).

:func:`compiled_solver` generates the C code of a solver's NLP functions
(``casadi.CodeGenerator``: the same functions ``generate_dependencies``
writes), names the shared library by the SHA-256 of that code, the flags and
the CasADi version, builds it if it is not in the cache yet (write to a
temporary name, then rename: concurrent processes never load a half-written
file) and loads it with ``casadi.nlpsol(name, "ipopt", library, options)``. The
code only depends on the NLP's structure and constants (horizon, step,
footprint, weights, limits, spline windows), not on IPOPT's options, so
configurations that differ in solver options share one library.

Cache directory: ``$OCCPLAN_CACHE_DIR``, else ``$XDG_CACHE_HOME/occplan``, else
``~/.cache/occplan``; subdirectory ``casadi/``. Compiler: ``$CC``, else ``cc``.
Without a compiler (or if the build fails, or a cached library does not load) the
interpreted solver is used, with one warning; a library that does not load is removed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

from occplan.atomic import atomic_path

COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")
_PREFIX = "occplan_mpc_nlp"


def cache_dir() -> Path:
    """Directory of the compiled NLP libraries (module docstring)."""
    root = os.environ.get("OCCPLAN_CACHE_DIR")
    if root:
        return Path(root) / "casadi"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "occplan" / "casadi"


def compiler() -> str | None:
    """Path of the C compiler (``$CC`` or ``cc``), or None if there is none."""
    return shutil.which(os.environ.get("CC", "cc"))


def compiled_solver(solver: ca.Function, name: str, options: dict) -> ca.Function | None:
    """``solver`` (an ``nlpsol`` with IPOPT) with compiled NLP functions, or None (with a
    warning) when no C compiler is found or the build fails; ``options`` are the
    nlpsol options to load it with."""
    cc = compiler()
    if cc is None:
        warnings.warn("occplan: no C compiler ($CC or cc) found: the CasADi MPC back end runs "
                      "its NLP functions interpreted (slower)", RuntimeWarning,
                      stacklevel=3)  # fmt: skip
        return None
    with tempfile.TemporaryDirectory(prefix="occplan_nlp_") as tmp:
        gen = ca.CodeGenerator(f"{_PREFIX}.c")
        gen.add(solver.oracle())
        for fname in solver.get_function():
            gen.add(solver.get_function(fname))
        gen.generate(tmp + os.sep)
        source = Path(tmp) / f"{_PREFIX}.c"
        key = hashlib.sha256(source.read_bytes())
        key.update(" ".join(COMPILE_FLAGS).encode())
        key.update(ca.__version__.encode())
        library = cache_dir() / f"{_PREFIX}_{key.hexdigest()[:16]}.so"
        if not library.exists():
            try:
                with atomic_path(library) as out:
                    subprocess.run([cc, *COMPILE_FLAGS, str(source), "-o", str(out), "-lm"],
                                   check=True, capture_output=True, text=True)  # fmt: skip
            except (OSError, subprocess.CalledProcessError) as err:
                detail = getattr(err, "stderr", "") or str(err)
                warnings.warn(f"occplan: building the CasADi MPC's NLP functions failed ({cc}): "
                              f"{detail.strip()[:300]}; running them interpreted (slower)",
                              RuntimeWarning, stacklevel=3)  # fmt: skip
                return None
    return load_library(library, name, options)


def load_library(library: Path, name: str, options: dict) -> ca.Function | None:
    """``nlpsol`` with IPOPT from a compiled NLP library, or None (with a warning) if it
    does not load (built for another machine, damaged): the file is then removed so
    that the next setup builds it again."""
    try:
        return ca.nlpsol(name, "ipopt", str(library), options)
    except RuntimeError as err:
        warnings.warn(f"occplan: the compiled CasADi NLP {library} does not load "
                      f"({str(err).strip()[:200]}); removed, running the NLP interpreted",
                      RuntimeWarning, stacklevel=3)  # fmt: skip
        library.unlink(missing_ok=True)
        return None
