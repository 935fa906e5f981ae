"""Which bind addresses reach beyond this machine (for the start-up warning about serving without API keys)."""

from __future__ import annotations

import ipaddress


def is_loopback(host: str) -> bool:
    """True for addresses only this machine reaches (127.0.0.0/8, ::1, ``localhost``).

    The wildcard addresses (``0.0.0.0``, ``::``, empty) and any other name or address count as reachable
    from outside: a host name cannot be told apart without resolving it, and the warning errs on the safe side.
    """
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def unauthenticated_exposure(settings) -> str | None:
    """A warning when a non-loopback address is served with authentication off (no API keys), else None."""
    if settings.api_keys:
        return None
    exposed = [f"{name} {host}" for name, host in (("gRPC", settings.grpc_host), ("HTTP", settings.http_host))
               if not is_loopback(host)]
    if not exposed:
        return None
    return (f"serving {' and '.join(exposed)} beyond loopback WITHOUT authentication: anyone who reaches these "
            "addresses can read and change every session; set --api-keys (EMBODIEDSPLAT_API_KEYS) or bind 127.0.0.1")


__all__ = ["is_loopback", "unauthenticated_exposure"]
