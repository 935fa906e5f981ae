"""Schemathesis against the live server's /openapi.json: bounded, seeded, no answer is a 5xx, and every
answer is one the document lists (status, media type, body schema).

Half of the generated cases are pointed at a real session with a small map, so that the bodies
reach the handlers (query, segment, render, export) instead of stopping at 404.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

schemathesis = pytest.importorskip("schemathesis")

from embodiedsplat_client import Client, pb  # noqa: E402
from embodiedsplat_server.app import ServiceThread  # noqa: E402
from hypothesis import HealthCheck, Phase, given, seed  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from hypothesis import settings as hsettings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,  # noqa: E402
                                               status_code_conformance)
from svc_helpers import settings, small_frame  # noqa: E402

SID = "fuzz-map"


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    # renders bounded so that a generated 4096 x 4096 request is refused, not rasterised for seconds
    st = settings(tmp_path_factory.mktemp("fuzz"), max_render_pixels=64 * 64, render_memory_mb=16, max_sessions=128)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session(SID)
        assert s.stream([small_frame(0), small_frame(1, feature=1)]).acks[0].num_gaussians > 0
        yield svc


CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
EXAMPLES = 25   # per operation and generation mode: ~550 requests, bounded and seeded


@pytest.mark.parametrize("mode", ["positive", "negative"])
def test_no_server_errors(fuzz_server, mode):
    from schemathesis import GenerationMode

    schema = schemathesis.openapi.from_url(f"{fuzz_server.http_url}/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 10
    answers: dict[int, int] = {}
    for op in operations:
        @given(case=op.as_strategy(generation_mode=GenerationMode(mode)))
        @seed(20261215)
        @hsettings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                   suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
        def run(case):
            if "sid" in (case.path_parameters or {}) and case.method != "DELETE" and _coin(case):
                case.path_parameters["sid"] = SID   # reach the handlers, not only the 404 of a random id
            response = case.call(timeout=60)
            answers[response.status_code] = answers.get(response.status_code, 0) + 1
            # the answer is one the document lists: its status, media type and (JSON) schema
            case.validate_response(response, checks=CHECKS)
            assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:500])
        try:
            run()
        except Unsatisfiable:   # nothing to break in e.g. GET /healthz: no negative case exists
            assert mode == "negative", op.label
    assert sum(answers.values()) >= len(operations) and not [c for c in answers if c >= 500], answers
    print(f"{mode}: {sum(answers.values())} requests, statuses {dict(sorted(answers.items()))}")


def _coin(case) -> bool:
    """A stable half of the cases (by their body, path and query: a route without a body keeps a random
    id in half of its cases too), without drawing from hypothesis."""
    key = repr((case.body, case.path_parameters, case.query))
    return zlib.crc32(key.encode("utf-8", "backslashreplace")) % 2 == 0


def test_the_fuzzed_session_still_answers(fuzz_server):
    import httpx

    with httpx.Client(base_url=fuzz_server.http_url, timeout=60) as h:
        r = h.post(f"/v1/sessions/{SID}/query", json={"embedding": np.eye(8)[0].tolist()})
        assert r.status_code == 200 and r.json()["queries"][0]["top"], r.text


STATEFUL_SCENARIOS = 30   # scenarios of at most STATEFUL_STEPS linked calls each: ~150 requests, seeded
STATEFUL_STEPS = 6


def test_stateful_create_stream_query_export_delete(fuzz_server):
    """Schemathesis' stateful phase over the document's OpenAPI links: a scenario creates a session (or
    reads one), then follows the links to the session's routes with the id the answer carried, and can
    delete it and go on calling it. Every created session gets two frames over gRPC right after its
    201, as a client would stream them, so the map routes work on a real map. No answer is a 5xx, every
    answer is one the document lists."""
    schema = schemathesis.openapi.from_url(f"{fuzz_server.http_url}/openapi.json")
    calls: dict[tuple[str, str, int], int] = {}
    created: list[str] = []
    client = Client(fuzz_server.grpc_target, fuzz_server.http_url)

    class Scenarios(schema.as_state_machine()):
        def after_call(self, response, case):
            calls[(case.method, case.operation.path, response.status_code)] = \
                calls.get((case.method, case.operation.path, response.status_code), 0) + 1
            if (case.method, case.operation.path, response.status_code) == ("POST", "/v1/sessions", 201):
                sid = response.json()["session_id"]
                created.append(sid)
                acks = client.session(sid).stream([small_frame(0), small_frame(1, feature=1)]).acks
                if isinstance(case.body, dict) and case.body.get("variant") == "full":
                    # the full variant's shipped 3D weights take the default 384-d space, not these 8-d
                    # features: every frame is refused, naming the field, and the session goes on
                    assert all(a.status == pb.FrameAck.STATUS_REJECTED and a.field == "perception.embedding_space"
                               for a in acks), acks
                else:
                    assert acks[0].num_gaussians > 0, acks

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            case.validate_response(response, checks=CHECKS)
            assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:500])

    try:
        Scenarios.run(settings=hsettings(
            max_examples=STATEFUL_SCENARIOS, stateful_step_count=STATEFUL_STEPS, deadline=None, derandomize=True,
            database=None, suppress_health_check=list(HealthCheck), phases=[Phase.generate]))
    finally:
        client.close()
    total = sum(calls.values())
    print(f"stateful: {total} requests, {len(created)} sessions created, "
          f"{sorted((f'{m} {p} {s}', n) for (m, p, s), n in calls.items())}")
    assert not [k for k in calls if k[2] >= 500], calls
    # the links were followed: routes of a created session answered from its map, and deletes happened
    linked_ok = {(m, p) for (m, p, s), n in calls.items() if "{sid}" in p and s in (200, 204)}
    assert len(created) >= 3 and len(linked_ok) >= 4, (created, calls)
    assert ("DELETE", "/v1/sessions/{sid}") in linked_ok, calls
