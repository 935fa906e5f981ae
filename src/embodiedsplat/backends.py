"""The compute-backend vocabulary shared by every engine stage (and by ``kernels`` and ``render``).

* ``"torch"``: the reference implementation; runs on any device (it is the CUDA path).
* ``"numba"``: CPU kernels that compute what the torch reference computes; CPU tensors only.
* ``"auto"``: ``"numba"`` where the stage has a numba kernel for the inputs (CPU tensors of the
  kernel's dtype), ``"torch"`` otherwise.

The backend is a runtime choice of the caller, never a property of a map: a map built with one
backend loads and continues with any other. numba is a hard dependency of the package.
"""

from __future__ import annotations

import torch

from .errors import ConfigError

BACKENDS = ("auto", "numba", "torch")


def check_backend(backend: str, allowed: tuple[str, ...] = BACKENDS, field: str = "backend") -> str:
    """Raise :class:`ConfigError` unless ``backend`` is one of ``allowed``; returns it."""
    if not isinstance(backend, str) or backend not in allowed:
        raise ConfigError(field, f"got {backend!r}, expected one of {', '.join(map(repr, allowed))}")
    return backend


def resolve_backend(backend: str, device: torch.device, numba_fits: bool = True, field: str = "backend") -> str:
    """The concrete backend ("numba" or "torch") a stage runs with.

    Args:
        backend: "auto", "numba" or "torch".
        device: device of the stage's tensors.
        numba_fits: whether the stage's numba kernel handles these inputs (e.g. float32 only);
            "auto" then picks it on CPU, and an explicit "numba" on inputs it cannot take raises.
    Raises:
        ConfigError: an unknown name, or "numba" for CUDA tensors / inputs its kernel does not take.
    """
    check_backend(backend, field=field)
    device = torch.device(device)
    if backend == "auto":
        return "numba" if (device.type == "cpu" and numba_fits) else "torch"
    if backend == "numba":
        if device.type != "cpu":
            raise ConfigError(field, f"'numba' runs on CPU tensors only, got tensors on {device}")
        if not numba_fits:
            raise ConfigError(field, "'numba' has no kernel for these inputs (dtype or layout); use 'auto' or 'torch'")
    return backend
