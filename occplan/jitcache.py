"""Whether numba can cache compiled kernels, so that ``cache=True`` never stops an import.

numba looks for a writable cache directory (beside the module's bytecode, then
``NUMBA_CACHE_DIR`` or the user cache) when a ``@njit(cache=True)`` function is
*defined*; with none it raises at import time, and the ``occplan`` CLI imports the
kernels while it builds its parser. The kernel modules ask :func:`cache_available`
first and compile without a cache (every process compiles again: slower start,
same results) when it says no, with one warning.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable


def cache_available(probe: Callable) -> bool:
    """True where numba finds a cache location for the source file of ``probe`` (a
    function defined in the kernel module, e.g. a lambda)."""
    from numba.core.caching import FunctionCache

    try:
        FunctionCache(probe)
    except RuntimeError as err:  # numba: "cannot cache function ...: no locator available"
        warnings.warn(f"occplan: numba cannot cache compiled kernels ({err}); compiling them "
                      "in every process (set NUMBA_CACHE_DIR to a writable directory)",
                      RuntimeWarning, stacklevel=2)
        return False
    return True


__all__ = ["cache_available"]
