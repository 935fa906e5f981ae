"""The server binds loopback unless told otherwise, and warns when it serves other addresses without API keys."""

from __future__ import annotations

import logging

import pytest
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.exposure import is_loopback, unauthenticated_exposure
from embodiedsplat_server.settings import Settings, parse_args
from svc_helpers import settings


def test_default_bind_is_loopback(monkeypatch):
    for name in ("EMBODIEDSPLAT_GRPC_HOST", "EMBODIEDSPLAT_HTTP_HOST"):
        monkeypatch.delenv(name, raising=False)
    s = Settings()
    assert (s.grpc_host, s.http_host) == ("127.0.0.1", "127.0.0.1")
    assert unauthenticated_exposure(s) is None
    flags = parse_args(["--http-host", "0.0.0.0"])
    assert (flags.grpc_host, flags.http_host) == ("127.0.0.1", "0.0.0.0")
    monkeypatch.setenv("EMBODIEDSPLAT_GRPC_HOST", "0.0.0.0")
    assert Settings().grpc_host == "0.0.0.0"


@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.8.9.1", True), ("::1", True), ("[::1]", True), ("localhost", True),
    ("0.0.0.0", False), ("::", False), ("", False), ("10.0.0.5", False), ("example.org", False),
])
def test_is_loopback(host, loopback):
    assert is_loopback(host) is loopback


def test_warning_names_exposed_addresses_without_keys():
    w = unauthenticated_exposure(Settings(grpc_host="127.0.0.1", http_host="0.0.0.0", api_keys=[]))
    assert w is not None and "HTTP 0.0.0.0" in w and "gRPC" not in w and "--api-keys" in w
    assert unauthenticated_exposure(Settings(grpc_host="0.0.0.0", http_host="0.0.0.0", api_keys=["k"])) is None


def test_start_warns_when_all_interfaces_are_served_without_keys(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="embodiedsplat.server")
    with ServiceThread(settings(tmp_path / "a", http_host="0.0.0.0")):
        pass
    warned = [r for r in caplog.records if "WITHOUT authentication" in r.getMessage()]
    assert len(warned) == 1 and warned[0].levelno == logging.WARNING
    caplog.clear()
    with ServiceThread(settings(tmp_path / "b")):  # loopback only
        pass
    assert not [r for r in caplog.records if "WITHOUT authentication" in r.getMessage()]
