"""Fixtures of the service tests: real servers on loopback with random ports, supplied perception."""

from __future__ import annotations

import pytest

pytest.importorskip("grpc")
pytest.importorskip("embodiedsplat_client")

from embodiedsplat_server.app import ServiceThread  # noqa: E402
from svc_helpers import settings  # noqa: E402


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceThread(settings(tmp_path_factory.mktemp("svc"))) as svc:
        yield svc


@pytest.fixture
def client(server):
    from embodiedsplat_client import Client

    with Client(server.grpc_target, server.http_url) as c:
        yield c
