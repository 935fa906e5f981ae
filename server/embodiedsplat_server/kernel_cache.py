"""Where this process caches its compiled numba kernels (a process setting, like torch's thread count).

numba compiles a kernel on its first call for each argument-type signature (seconds each: ~9 s for the
query scorer) and, for the ``cache=True`` kernels, writes the machine code next to the source
(``__pycache__``) or, when that is not writable (an installed package, a container's read-only
image), to a per-user cache that a fresh container does not have. :func:`use_kernel_cache` points
every kernel at one directory the service owns (``<data_dir>/cache/numba`` by default, a volume in
the container images), so a restart loads the machine code instead of compiling it again.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("embodiedsplat.server")

_PACKAGES = ("embodiedsplat", "embodiedsplat_server")


def kernel_dispatchers() -> list:
    """The numba dispatchers (``@njit`` functions) defined in the modules of the engine and the server
    imported so far, in a stable order."""
    if "numba" not in sys.modules:
        return []
    from numba.core.dispatcher import Dispatcher

    found = []
    for name in sorted(sys.modules):
        if name.split(".")[0] not in _PACKAGES:
            continue
        module = sys.modules[name]
        for attr, value in sorted(vars(module).items()):
            if isinstance(value, Dispatcher) and getattr(value, "__module__", name) == name:
                found.append(value)
    return found


def compiled_signatures() -> dict[str, int]:
    """``{"module.function": number of compiled signatures}`` of :func:`kernel_dispatchers`: a kernel
    compiled (or loaded from the cache) for a new argument-type signature adds one."""
    return {f"{d.__module__}.{d.__name__}": len(d.signatures) for d in kernel_dispatchers()}


def use_kernel_cache(directory: str | os.PathLike | None, override: bool = True) -> Path | None:
    """Cache the compiled kernels of this process in ``directory`` (created), and return it.

    Sets ``NUMBA_CACHE_DIR`` (read by numba when a ``cache=True`` kernel is defined) and re-points the
    kernels already defined, so it works whatever was imported before. ``override=False`` keeps a
    ``NUMBA_CACHE_DIR`` that is already set (the operator's choice) and returns that instead; ``None``
    goes back to numba's default places (``__pycache__`` beside the source, else a per-user cache).
    Kernels compiled in memory before the call stay compiled; only their files go to the new place.
    """
    if not override and os.environ.get("NUMBA_CACHE_DIR"):
        directory = os.environ["NUMBA_CACHE_DIR"]
    path = None
    if directory is None:
        os.environ.pop("NUMBA_CACHE_DIR", None)
    else:
        path = Path(directory).expanduser().resolve()
        path.mkdir(parents=True, exist_ok=True)
        os.environ["NUMBA_CACHE_DIR"] = str(path)
    if "numba" in sys.modules:
        from numba.core import config

        config.reload_config()  # numba read the environment when it was imported
        for dispatcher in kernel_dispatchers():
            # cache=True kernels only (numba keeps the cache object private; a new one reads CACHE_DIR now)
            if dispatcher._cache.__class__.__name__ != "NullCache":
                dispatcher.enable_caching()
    log.debug("numba kernel cache: %s", path or "numba's default")
    return path
