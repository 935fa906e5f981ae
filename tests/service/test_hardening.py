"""No input breaks a session (issue 12): each hostile input of the issue's table is refused with a
problem document / gRPC status naming the field or limit, nothing is created or stored, and the
session goes on answering afterwards. Row numbers refer to the issue's table."""

from __future__ import annotations

import io
import json
import re
import zipfile

import grpc
import httpx
import numpy as np
import pytest
from embodiedsplat_client import Client, pb
from embodiedsplat_server.app import ServiceThread
from PIL import Image
from svc_helpers import D, settings, small_frame

from embodiedsplat.io.ply import read_ply

PROBLEM = "application/problem+json"
INVALID = grpc.StatusCode.INVALID_ARGUMENT.value[0]
EXHAUSTED = grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
H = W = 16


def strict_json(r: httpx.Response) -> dict:
    """The body as JSON, refusing NaN / Infinity (what a standard JSON client would do)."""
    def no_constants(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(r.content, parse_constant=no_constants)


def problem_of(r: httpx.Response, status: int, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    p = strict_json(r)
    assert p["status"] == status
    if field is not None:
        assert p["field"] == field, p
    return p


def frame(seq: int, pose=None, K=(20.0, 20.0, 8.0, 8.0), feature: int = 0) -> pb.Frame:
    return small_frame(seq, pose, K, feature, size=H)


def translated(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def camera() -> dict:
    return {"pose": np.eye(4).tolist(), "intrinsics": {"fx": 20.0, "fy": 20.0, "cx": 8.0, "cy": 8.0},
            "width": W, "height": H}


@pytest.fixture(scope="module")
def mapped(server):
    """A session holding a small map (one applied frame)."""
    with Client(server.grpc_target, server.http_url) as c:
        s = c.create_session("hardening-map")
        (ack,) = s.stream([frame(0)]).acks
        assert ack.status == pb.FrameAck.STATUS_APPLIED and ack.num_gaussians > 0
        yield s.id


def answers(client, sid: str) -> None:
    """The session still answers a query, a segment and a render."""
    q = client.http.post(f"/v1/sessions/{sid}/query", json={"embedding": np.eye(D)[0].tolist(), "top_k": 3})
    assert q.status_code == 200 and strict_json(q)["queries"][0]["top"], q.text
    seg = client.http.post(f"/v1/sessions/{sid}/segment", json={"embeddings": np.eye(D)[:2].tolist()})
    assert seg.status_code == 200, seg.text
    r = client.http.post(f"/v1/sessions/{sid}/render", json=camera() | {"mode": "depth"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text


# -- row 1, 9, 13: frame numbers --------------------------------------------------------------------
def test_row1_far_poses_are_rejected_and_the_session_goes_on(server, client):
    s = client.create_session()
    assert s.stream([frame(0)]).acks[0].status == pb.FrameAck.STATUS_APPLIED
    bad = [frame(1, pose=translated([1e308, 0, 0])),          # finite in float64, inf in float32
           frame(2, pose=translated([0, 0, 2e4]))]            # beyond the default world bound (1e4 m)
    acks = s.stream(bad + [frame(3, pose=translated([0.05, 0, 0]), feature=1)]).acks
    assert [a.status for a in acks[:2]] == [pb.FrameAck.STATUS_REJECTED] * 2
    assert [(a.code, a.field) for a in acks[:2]] == [(INVALID, "pose")] * 2
    assert "float32" in acks[0].error and "world bound" in acks[1].error
    assert acks[2].status != pb.FrameAck.STATUS_REJECTED
    answers(client, s.id)
    g = server.manager.get(s.id).mapper.gaussians()
    assert np.isfinite(g.means.numpy()).all() and np.abs(g.means.numpy()).max() < 100
    # the bound is a setting: at 10 m a camera 20 m away is refused, the unary call says so
    st = server.manager.settings
    old, st.world_bound_m = st.world_bound_m, 10.0
    try:
        with pytest.raises(grpc.RpcError) as e:
            s.add_frame(frame(4, pose=translated([20.0, 0, 0])))
    finally:
        st.world_bound_m = old
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "+-10 m" in e.value.details()
    assert s.add_frame(frame(5, pose=translated([20.0, 0, 0]), feature=2)).status != pb.FrameAck.STATUS_REJECTED


@pytest.mark.parametrize("K, field", [
    ((1e-300, 1e-300, 8.0, 8.0), "intrinsics.fx"),            # was a ZeroDivisionError -> INTERNAL
    ((20.0, 1e-4, 8.0, 8.0), "intrinsics.fy"),                # below the sane focal range
    ((20.0, 20.0, 1e30, 8.0), "intrinsics.cx"),
    ((20.0, 20.0, 8.0, float("inf")), "intrinsics.cy"),
])
def test_row9_bad_intrinsics_are_invalid_argument_naming_the_field(client, K, field):
    s = client.create_session()
    (ack,) = s.stream([frame(0, K=K)]).acks
    assert ack.status == pb.FrameAck.STATUS_REJECTED and (ack.code, ack.field) == (INVALID, field), ack
    with pytest.raises(grpc.RpcError) as e:
        s.add_frame(frame(1, K=K))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and field in e.value.details()
    assert s.add_frame(frame(2)).status == pb.FrameAck.STATUS_APPLIED


@pytest.mark.parametrize("scale", [1e-30, 1e30, float("nan"), -1.0])
def test_depth_scale_out_of_range_is_rejected(client, scale):
    s = client.create_session()
    msg = frame(0)
    msg.depth.scale = scale
    (ack,) = s.stream([msg]).acks
    assert ack.status == pb.FrameAck.STATUS_REJECTED and (ack.code, ack.field) == (INVALID, "depth.scale"), ack


def jpeg_claiming(width: int, height: int) -> bytes:
    """A real 16x16 JPEG whose SOF0 header says ``width`` x ``height``."""
    buf = io.BytesIO()
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(buf, format="JPEG")
    data = bytearray(buf.getvalue())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
@pytest.mark.parametrize("side", [20000, 10000])   # over Pillow's bomb guard / only over ours
def test_row13_huge_image_header_is_resource_exhausted(client, side):
    s = client.create_session()
    msg = frame(0)
    msg.color.CopyFrom(pb.ColorImage(encoding=pb.ColorImage.ENCODING_JPEG, data=jpeg_claiming(side, side)))
    (ack,) = s.stream([msg]).acks
    assert ack.status == pb.FrameAck.STATUS_REJECTED and ack.code == EXHAUSTED and ack.field == "color.data", ack
    assert str(4096 * 4096) in ack.error
    assert s.add_frame(frame(1)).status == pb.FrameAck.STATUS_APPLIED


# -- row 12: garbage protobuf -----------------------------------------------------------------------
def test_row12_garbage_protobuf_is_invalid_argument(server, client):
    garbage = b"\xff\xff\xff\xff\x0fnot a protobuf"
    ch = grpc.insecure_channel(server.grpc_target)
    raw = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
    for method in ("AddFrame", "CreateSession", "GetSession"):
        with pytest.raises(grpc.RpcError) as e:
            ch.unary_unary(f"/embodiedsplat.v1.Ingest/{method}", **raw)(garbage, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (method, e.value)
        assert re.search(r"not a (valid protobuf|Frame message)", e.value.details()), e.value.details()
    s = client.create_session()
    good = frame(0)
    good.session_id = s.id
    stream = ch.stream_stream("/embodiedsplat.v1.Ingest/StreamFrames", **raw)
    with pytest.raises(grpc.RpcError) as e:
        list(stream(iter([good.SerializeToString(), garbage]), timeout=60))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert client.session(s.id).info().frames_received == 1   # the good frame went in, the session is fine
    ch.close()


# -- rows 2, 10: session ids and names --------------------------------------------------------------
@pytest.mark.parametrize("raw, field", [
    (b'{"name": "\\ud800"}', "name"),                    # a lone surrogate: not UTF-8
    (b'{"name": "a\\u0000b"}', "name"),                  # a control character
    (b'{"name": "' + b"n" * 257 + b'"}', "name"),
    (b'{"session_id": "abc\\n"}', "session_id"),          # "$" of re.match accepted the newline
    (b'{"session_id": "../x"}', "session_id"),
])
def test_rows2_10_bad_names_and_ids_create_nothing(server, client, raw, field):
    before = strict_json(client.http.get("/v1/sessions"))["sessions"]
    files_before = {p.name for p in server.manager.settings.snapshot_dir.iterdir()}
    r = client.http.post("/v1/sessions", content=raw, headers={"content-type": "application/json"})
    problem_of(r, 422, field)
    after = client.http.get("/v1/sessions")
    assert after.status_code == 200 and len(strict_json(after)["sessions"]) == len(before)
    # nothing written for the refused request (a generated hex id of another test may contain "abc")
    assert {p.name for p in server.manager.settings.snapshot_dir.iterdir()} <= files_before
    assert not [p.name for p in server.manager.settings.snapshot_dir.iterdir() if "\n" in p.name or ".." in p.name]


def test_rows2_10_bad_names_and_ids_over_grpc(client):
    for kw, field in ((dict(session_id="abc\n"), "session_id"), (dict(name="bell\x07"), "name")):
        with pytest.raises(grpc.RpcError) as e:
            client.create_session(**kw)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and field in e.value.details()
    assert client.create_session(name="ünïcode ok").info().name == "ünïcode ok"


# -- rows 3, 4: NaN numbers and bad strings in requests ---------------------------------------------
@pytest.mark.parametrize("route, raw, field", [
    ("query", b'{"embedding": [1, 0, 0, 0, 0, 0, 0, 0], "top_k": NaN}', "top_k"),
    ("query", b'{"embedding": [1, 0, 0, 0, 0, 0, 0, NaN]}', "embedding.list[float].7"),  # the [D] branch of the union
    ("query", b'{"texts": ["mug", "\\udc00"]}', "texts[1]"),
    ("query", b'{"text": "\\ud800"}', "text"),
    ("segment", b'{"classes": ["\\ud800"]}', "classes[0]"),
    ("segment", b'{"embeddings": [[Infinity, 0, 0, 0, 0, 0, 0, 0]]}', "embeddings.0.0"),
    ("render", None, "min_alpha"),
    ("render", None, "intrinsics.fx"),
])
def test_rows3_4_nan_and_surrogates_are_422(mapped, client, route, raw, field):
    if raw is None:
        body = json.dumps(camera(), allow_nan=True)[:-1]
        raw = (body + (', "min_alpha": NaN}' if field == "min_alpha" else "}")).encode()
        if field == "intrinsics.fx":
            raw = raw.replace(b'"fx": 20.0', b'"fx": Infinity')
    r = client.http.post(f"/v1/sessions/{mapped}/{route}", content=raw, headers={"content-type": "application/json"})
    problem_of(r, 422, field)
    answers(client, mapped)


# -- row 5: export of an empty session --------------------------------------------------------------
def test_row5_export_of_an_empty_session_is_a_valid_empty_file(client, tmp_path):
    s = client.create_session()
    r = client.http.get(f"/v1/sessions/{s.id}/export", params={"format": "ply"})
    assert r.status_code == 200
    (tmp_path / "e.ply").write_bytes(r.content)
    table = read_ply(tmp_path / "e.ply")
    assert table.shape == (0,) and {"x", "opacity", "rot_0"} <= set(table.dtype.names)
    r = client.http.get(f"/v1/sessions/{s.id}/export", params={"format": "ply", "semantics": "true"})
    assert r.status_code == 200
    (tmp_path / "s.ply").write_bytes(r.content)
    table = read_ply(tmp_path / "s.ply")
    assert table.shape == (0,) and {"x", "opacity", "sem_idx_0"} <= set(table.dtype.names)
    r = client.http.get(f"/v1/sessions/{s.id}/export", params={"format": "splat"})
    assert r.status_code == 200 and r.content == b""
    r = client.http.get(f"/v1/sessions/{s.id}/export", params={"format": "zip"})
    assert r.status_code == 200
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert json.loads(z.read("meta.json"))["num_gaussians"] == 0
        assert np.load(io.BytesIO(z.read("codebook.npy"))).shape[0] == 0


# -- rows 6, 7, 8: limits ---------------------------------------------------------------------------
def limit_of(r: httpx.Response, status: int, field: str, limit: str, value) -> dict:
    p = problem_of(r, status, field)
    assert p["limit"] == limit and p["limit_value"] == value, p
    assert limit in p["detail"] and str(value) in p["detail"]
    return p


def test_row6_text_length_limit(mapped, client, server):
    cap = server.manager.settings.max_text_chars
    for route, body, field in (("query", {"text": "m" * (cap + 1)}, "text"),
                               ("query", {"texts": ["ok", "m" * (cap + 1)]}, "texts[1]"),
                               ("segment", {"classes": ["m" * (cap + 1)]}, "classes[0]")):
        limit_of(client.http.post(f"/v1/sessions/{mapped}/{route}", json=body), 422, field, "max_text_chars", cap)


def test_row6_body_size_limit_before_parsing(tmp_path):
    cap = 64 * 1024
    with ServiceThread(settings(tmp_path, mapper="noop", max_body_bytes=cap)) as svc:
        http = httpx.Client(base_url=svc.http_url, timeout=60)
        sid = http.post("/v1/sessions", json={}).json()["session_id"]
        big = json.dumps({"text": "m" * (4 * cap)}).encode()
        for route in ("query", "segment", "render"):   # with Content-Length: refused before a byte is read
            r = http.post(f"/v1/sessions/{sid}/{route}", content=big, headers={"content-type": "application/json"})
            limit_of(r, 413, "body", "max_body_bytes", cap)

        def chunks():                                  # chunked, no Content-Length: refused once past the cap
            for _ in range(8):
                yield b" " * (cap // 4)
        for route in ("query", "segment"):
            r = http.post(f"/v1/sessions/{sid}/{route}", content=chunks(), headers={"content-type": "application/json"})
            limit_of(r, 413, "body", "max_body_bytes", cap)
        r = http.post("/v1/sessions", content=chunks(), headers={"content-type": "application/json"})
        limit_of(r, 413, "body", "max_body_bytes", cap)
        for route, body in (("query", {"embedding": [1.0] * D}), ("segment", {"embeddings": [[1.0] * D]})):
            r = http.post(f"/v1/sessions/{sid}/{route}", json=body)   # a small body goes through: this noop
            assert "no map" in problem_of(r, 409)["detail"]            # server keeps no map (was a 500)
        assert http.get(f"/v1/sessions/{sid}/export").status_code == 409
        http.close()


@pytest.mark.parametrize("route, body, field, limit", [
    ("segment", {"classes": [f"c{i}" for i in range(1025)]}, "classes", "max_classes"),
    ("segment", {"embeddings": [[1.0] * D] * 1025}, "embeddings", "max_embedding_rows"),
    ("query", {"texts": [f"t{i}" for i in range(257)]}, "texts", "max_texts"),
    ("query", {"embedding": [[1.0] * D] * 1025}, "embedding", "max_embedding_rows"),
    ("render", camera() | {"mode": "labels", "classes": [f"c{i}" for i in range(1025)]}, "classes", "max_classes"),
    ("render", camera() | {"mode": "labels", "embeddings": [[1.0] * D] * 1025}, "embeddings", "max_embedding_rows"),
])
def test_row7_every_list_is_capped(mapped, client, server, route, body, field, limit):
    value = getattr(server.manager.settings, limit)
    limit_of(client.http.post(f"/v1/sessions/{mapped}/{route}", json=body), 422, field, limit, value)


@pytest.mark.parametrize("side, classes", [(4096, 1024), (1024, 256), (4096, 64)])   # 137, 2.2, 9.9 GB
def test_row8_render_memory_budget(mapped, client, server, side, classes):
    body = camera() | {"mode": "labels", "width": side, "height": side,
                       "intrinsics": {"fx": side * 1.2, "fy": side * 1.2, "cx": side / 2, "cy": side / 2},
                       "embeddings": np.eye(D)[np.arange(classes) % D].tolist()}
    p = limit_of(client.http.post(f"/v1/sessions/{mapped}/render", json=body), 413,
                 "classes" if classes > 1 else "width", "render_memory_mb", server.manager.settings.render_memory_mb)
    assert f"{side} x {side}" in p["detail"] and str(classes) in p["detail"]
    small = body | {"width": 64, "height": 48, "embeddings": np.eye(D)[:4].tolist(),
                    "intrinsics": {"fx": 60.0, "fy": 60.0, "cx": 32.0, "cy": 24.0}}
    r = client.http.post(f"/v1/sessions/{mapped}/render", json=small, headers={"accept": "application/x-npy"})
    assert r.status_code == 200 and np.load(io.BytesIO(r.content)).shape == (48, 64)


def test_row8_budget_is_a_setting(mapped, client, server):
    st = server.manager.settings
    body = camera() | {"mode": "heatmap", "embedding": [1.0] * D, "topk": 16}   # 4 B * 256 * (2 + 64) = 66 kB
    old, st.render_memory_mb = st.render_memory_mb, 0.03
    try:
        limit_of(client.http.post(f"/v1/sessions/{mapped}/render", json=body), 413, "width", "render_memory_mb", 0.03)
        assert client.http.post(f"/v1/sessions/{mapped}/render", json=body | {"topk": 4}).status_code == 200
    finally:
        st.render_memory_mb = old


# -- row 17: malformed JSON -------------------------------------------------------------------------
@pytest.mark.parametrize("raw", [b'{"a":', b"not json", b'{"name": "\xff"}', b"[1, 2"])
def test_row17_malformed_json_is_400_everywhere(mapped, client, raw):
    titles = set()
    for path in ("/v1/sessions", f"/v1/sessions/{mapped}/query", f"/v1/sessions/{mapped}/segment",
                 f"/v1/sessions/{mapped}/render"):
        r = client.http.post(path, content=raw, headers={"content-type": "application/json"})
        p = problem_of(r, 400, "body")
        titles.add((p["title"], p["code"]))
    assert titles == {("Malformed JSON", "INVALID_ARGUMENT")}


def test_row17_empty_body_is_a_missing_body_everywhere(mapped, client):
    for path in (f"/v1/sessions/{mapped}/query", f"/v1/sessions/{mapped}/segment", f"/v1/sessions/{mapped}/render"):
        r = client.http.post(path, content=b"", headers={"content-type": "application/json"})
        p = problem_of(r, 422)
        assert p["code"] == "INVALID_ARGUMENT" and "required" in p["detail"].lower(), p


# -- rows 14, 16, 18: API keys ----------------------------------------------------------------------
def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def test_row18_keys_from_a_file_and_compared_in_constant_time(tmp_path, monkeypatch):
    import hmac

    from embodiedsplat_server.auth import ApiKeys

    key_file = tmp_path / "keys.txt"
    key_file.write_text("# mounted secret\nk-file-1\n\n  k-file-2  \n")
    st = settings(tmp_path, mapper="noop", api_keys=["k-flag"], api_keys_file=key_file)
    assert st.api_keys == ["k-flag", "k-file-1", "k-file-2"]
    calls = []
    real = hmac.compare_digest
    monkeypatch.setattr(hmac, "compare_digest", lambda a, b: calls.append(1) or real(a, b))
    keys = ApiKeys(st.api_keys)
    for presented, ok in (("k-flag", True), ("k-file-2", True), ("k-file", False), ("", False)):
        calls.clear()
        assert keys.check(presented) is ok
        assert len(calls) == 3          # every digest compared, wherever (and whether) the key matched
    with ServiceThread(st) as svc:
        with httpx.Client(base_url=svc.http_url) as h:
            assert h.get("/v1/sessions", headers=bearer("k-file-2")).status_code == 200
            assert h.get("/v1/sessions", headers=bearer("k-file-")).status_code == 401
        with Client(svc.grpc_target, svc.http_url, api_key="k-file-1") as c:
            assert c.create_session().info().state == "open"
        with Client(svc.grpc_target, svc.http_url, api_key="k-file-3") as c, pytest.raises(grpc.RpcError) as e:
            c.create_session()
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="no API keys"):
        settings(tmp_path, api_keys_file=empty)


def test_row14_metrics_show_session_ids_only_to_their_key(tmp_path):
    with ServiceThread(settings(tmp_path, mapper="noop", api_keys=["k1", "k2"])) as svc, \
            httpx.Client(base_url=svc.http_url) as h:
        sid = h.post("/v1/sessions", json={"session_id": "tenant-one-secret"}, headers=bearer("k1")).json()["session_id"]
        anonymous = h.get("/metrics")
        assert anonymous.status_code == 200 and "embodiedsplat_sessions 1.0" in anonymous.text
        assert sid not in anonymous.text and "embodiedsplat_gaussians{" not in anonymous.text
        assert sid not in h.get("/metrics", headers=bearer("k2")).text
        assert sid not in h.get("/metrics", headers=bearer("wrong")).text
        own = h.get("/metrics", headers=bearer("k1")).text
        assert f'embodiedsplat_gaussians{{session="{sid}"}}' in own


def test_row16_a_session_created_with_a_key_stays_owned_after_a_restart_without_keys(tmp_path):
    with ServiceThread(settings(tmp_path, api_keys=["k1"])) as svc, httpx.Client(base_url=svc.http_url) as h:
        owned = h.post("/v1/sessions", json={"session_id": "owned"}, headers=bearer("k1"))
        assert owned.status_code == 201
    with ServiceThread(settings(tmp_path)) as svc, httpx.Client(base_url=svc.http_url) as h:   # auth off now
        assert [s.id for s in svc.manager.sessions.values()] == ["owned"]   # restored, but served to nobody
        assert h.get("/v1/sessions").json()["sessions"] == []
        assert h.get("/v1/sessions/owned").status_code == 404
        assert h.post("/v1/sessions/owned/query", json={"embedding": [1.0] * D}).status_code == 404
        assert "owned" not in h.get("/metrics").text
        with Client(svc.grpc_target, svc.http_url) as c, pytest.raises(grpc.RpcError) as e:
            c.session("owned").info()
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert h.post("/v1/sessions", json={"session_id": "open-one"}).status_code == 201   # keyless ones work
    with ServiceThread(settings(tmp_path, api_keys=["k1"])) as svc, httpx.Client(base_url=svc.http_url) as h:
        assert [s["session_id"] for s in h.get("/v1/sessions", headers=bearer("k1")).json()["sessions"]] == ["owned"]


def test_row15_ids_are_namespaced_per_key(tmp_path):
    """k2 creating k1's id gets the answer of a free id (its own session); nothing of k1's is touched."""
    with ServiceThread(settings(tmp_path, api_keys=["k1", "k2"])) as svc, httpx.Client(base_url=svc.http_url) as h:
        a = h.post("/v1/sessions", json={"session_id": "same-id", "name": "one"}, headers=bearer("k1"))
        b = h.post("/v1/sessions", json={"session_id": "same-id", "name": "two"}, headers=bearer("k2"))
        assert a.status_code == b.status_code == 201
        again = h.post("/v1/sessions", json={"session_id": "same-id"}, headers=bearer("k1"))
        assert problem_of(again, 409)["code"] == "ALREADY_EXISTS"     # a key's own ids still clash
        with Client(svc.grpc_target, svc.http_url, api_key="k2") as c:
            assert c.session("same-id").stream([small_frame(0)]).acks[0].status == pb.FrameAck.STATUS_APPLIED
        one = h.get("/v1/sessions/same-id", headers=bearer("k1")).json()
        two = h.get("/v1/sessions/same-id", headers=bearer("k2")).json()
        assert (one["name"], one["frames_processed"]) == ("one", 0) and (two["name"], two["frames_processed"]) == ("two", 1)
        e1 = h.get("/v1/sessions/same-id/export", headers=bearer("k1"))
        e2 = h.get("/v1/sessions/same-id/export", headers=bearer("k2"))
        assert e1.status_code == e2.status_code == 200 and len(e2.content) > len(e1.content)
        for key in ("k1", "k2"):
            assert h.post("/v1/sessions/same-id/snapshot", headers=bearer(key)).status_code == 200
        folders = sorted(svc.manager.settings.snapshot_dir.glob("*same-id"))   # <key digest>.same-id, one per key
        assert len(folders) == 2 and all(list(f.glob("snap-*.snap")) for f in folders), folders
    with ServiceThread(settings(tmp_path, api_keys=["k1", "k2"])) as svc, httpx.Client(base_url=svc.http_url) as h:
        assert h.get("/v1/sessions/same-id", headers=bearer("k2")).json()["frames_processed"] == 1
        assert h.delete("/v1/sessions/same-id", headers=bearer("k2")).status_code == 204
        assert h.get("/v1/sessions/same-id", headers=bearer("k2")).status_code == 404
        assert h.get("/v1/sessions/same-id", headers=bearer("k1")).json()["name"] == "one"   # k1's is untouched
        assert len(list(svc.manager.settings.snapshot_dir.glob("*same-id"))) == 1
