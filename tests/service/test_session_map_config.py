"""The semantic storage layout of a session's map (``--codebook-dtype``, ``--semantic-weight-dtype`` and the
CreateSession option ``map_config``): validated, given to the map, kept across a restart (log replay and
snapshot), shown in the session's info and counted by the memory accounting; a compact session answers
queries as the engine does with the same config."""

from __future__ import annotations

import json

import grpc
import httpx
import numpy as np
import pytest
import torch
from embodiedsplat_client import Client, field_violations, pb
from embodiedsplat_server.app import ServiceThread
from embodiedsplat_server.codec import decode_frame
from embodiedsplat_server.sessions import SESSION_FILE, _read_session_file
from embodiedsplat_server.validation import SESSION_MAP_CONFIG
from embodiedsplat_server.warmup import FEATURE_DIM, synthetic_frames
from svc_helpers import settings

from embodiedsplat import MapConfig, OnlineMapper
from embodiedsplat.config import CODEBOOK_DTYPES, SEMANTIC_WEIGHT_DTYPES
from embodiedsplat.packed_codebook import PackedCodebook

COMPACT = {"codebook_dtype": "int11", "semantic_weight_dtype": "uint8"}
FRAMES = synthetic_frames(with_perception=True)   # 4 keyframes of walls (the last fuses), random unit features [16]


def unit_rows(n: int, seed: int) -> torch.Tensor:
    v = torch.randn((n, FEATURE_DIM), generator=torch.Generator().manual_seed(seed))
    return torch.nn.functional.normalize(v, dim=1)


def stream(client: Client, sid: str, frames=FRAMES):
    return client.session(sid).stream(iter(frames), total=len(frames))


def test_the_allow_list_is_the_engines():
    """Every value the engine takes is allowed per session, nothing else (the server's settings too), and the
    server's default layout is the engine's default (float32: docs/performance.md, "Session 9: service map
    config", says why)."""
    from embodiedsplat_server.settings import Settings

    assert SESSION_MAP_CONFIG == {"codebook_dtype": CODEBOOK_DTYPES, "semantic_weight_dtype": SEMANTIC_WEIGHT_DTYPES}
    for name, allowed in SESSION_MAP_CONFIG.items():
        assert Settings.model_fields[name].annotation.__args__ == allowed
        assert Settings.model_fields[name].default == MapConfig.__dataclass_fields__[name].default


def test_each_allowed_value_reaches_the_map_info_and_accounting(tmp_path):
    values = [("codebook_dtype", v) for v in CODEBOOK_DTYPES] + [("semantic_weight_dtype", v)
                                                                 for v in SEMANTIC_WEIGHT_DTYPES]
    with ServiceThread(settings(tmp_path, warm_up=False, max_sessions=len(values))) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        semantic = {}
        for i, (name, value) in enumerate(values):
            sid = f"s{i}"
            if i % 2:   # REST and gRPC alike
                r = httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": sid, "map_config": {name: value}})
                assert r.status_code == 201, r.text
            else:
                c.create_session(sid, map_config={name: value})
            expected = {**{n: "float32" for n in SESSION_MAP_CONFIG}, name: value}   # the rest: the server's
            mapper = svc.manager.get(sid).mapper
            assert {n: getattr(mapper.config, n) for n in SESSION_MAP_CONFIG} == expected
            stream(c, sid, FRAMES[:2])
            info = httpx.get(f"{svc.http_url}/v1/sessions/{sid}").json()
            assert info["map_config"] == expected
            assert dict(c.stub.GetSession(pb.GetSessionRequest(session_id=sid)).map_config) == expected
            book = mapper.gaussians().codebook
            assert isinstance(book, PackedCodebook) == value.startswith("int")
            if value.startswith("int"):
                assert book.bits == int(value[3:])
            elif name == "codebook_dtype":
                assert book.dtype == getattr(torch, value)
            else:
                assert mapper.gaussians().sem_w.dtype == getattr(torch, value)
            # the info's semantic bytes are the engine's accounting of this layout
            assert info["semantic_memory_bytes"] == mapper.stats()["memory"]["semantic_bytes"] > 0
            semantic[(name, value)] = info["semantic_memory_bytes"]
            answer = c.session(sid).query(embedding=unit_rows(1, i)[0].tolist(), top_k=5)
            assert len(answer["queries"][0]["top"]) == 5
        books = [semantic[("codebook_dtype", v)] for v in CODEBOOK_DTYPES]
        assert books[0] > books[1] > books[-1] and books[2:] == sorted(books[2:])   # fewer bits, fewer bytes
        weights = [semantic[("semantic_weight_dtype", v)] for v in SEMANTIC_WEIGHT_DTYPES]
        assert weights == sorted(weights, reverse=True) and len(set(weights)) == 3


@pytest.mark.parametrize(("body", "field", "seen"), [
    ({"cache_length": "4"}, "map_config.cache_length", "cannot choose 'cache_length'"),
    ({"device": "cuda"}, "map_config.device", "cannot choose 'device'"),
    ({"codebook_dtype": "int7"}, "map_config.codebook_dtype", "got 'int7', expected one of float32, float16, int8"),
    ({"codebook_dtype": ""}, "map_config.codebook_dtype", "got ''"),
    ({"semantic_weight_dtype": "int8"}, "map_config.semantic_weight_dtype", "expected one of float32, float16, uint8"),
    ({"codebook_dtype": 11}, "map_config.codebook_dtype", "string"),
    (["codebook_dtype=int11"], "map_config", "dict"),
])
def test_a_bad_map_config_is_a_422_naming_the_field(tmp_path, body, field, seen):
    with ServiceThread(settings(tmp_path, warm_up=False)) as svc:
        r = httpx.post(f"{svc.http_url}/v1/sessions", json={"session_id": "bad", "map_config": body})
        assert r.status_code == 422, r.text
        problem = r.json()
        assert problem["field"] == field and seen in problem["detail"], problem
        assert httpx.get(f"{svc.http_url}/v1/sessions/bad").status_code == 404   # nothing was created
        assert not (tmp_path / "sessions").exists() or not any((tmp_path / "sessions").iterdir())


@pytest.mark.parametrize(("layout", "field", "seen"), [
    ({"cache_length": "4"}, "map_config.cache_length", "expected one of codebook_dtype, semantic_weight_dtype"),
    ({"codebook_dtype": "int13"}, "map_config.codebook_dtype", "got 'int13', expected one of"),
    ({"semantic_weight_dtype": ""}, "map_config.semantic_weight_dtype", "got ''"),
    ({**COMPACT, "variant": "full"}, "map_config.variant", "cannot choose 'variant'"),
])
def test_a_bad_grpc_map_config_is_invalid_argument_naming_the_field(tmp_path, layout, field, seen):
    with ServiceThread(settings(tmp_path, warm_up=False)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        with pytest.raises(grpc.RpcError) as e:
            c.create_session("bad", map_config=layout)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        (got_field, description), = field_violations(e.value)
        assert got_field == field and seen in description, description
        assert httpx.get(f"{svc.http_url}/v1/sessions/bad").status_code == 404
        c.create_session("good", map_config=COMPACT)   # the server goes on


@pytest.mark.parametrize("snapshot", [False, True], ids=["log-replay", "snapshot"])
def test_the_layout_survives_a_restart_under_other_settings(tmp_path, snapshot):
    """A session keeps its layout, however the server's settings change: the session file holds the layout
    the map had (replayed from the log), a snapshot holds the packed map itself."""
    emb = unit_rows(3, 7)
    st = settings(tmp_path, warm_up=False, snapshot_on_shutdown=snapshot)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        c.create_session("packed", map_config=COMPACT)
        c.create_session("plain")   # the server's layout at its creation: float32
        for sid in ("packed", "plain"):
            stream(c, sid)
        before = {sid: c.session(sid).query(embedding=emb.tolist(), top_k=20)["queries"] for sid in ("packed", "plain")}
        files = {sid: json.loads((svc.manager.get(sid).directory / SESSION_FILE).read_text()) for sid in before}
    assert files["packed"]["map_config"] == COMPACT
    assert files["plain"]["map_config"] == {"codebook_dtype": "float32", "semantic_weight_dtype": "float32"}
    other = settings(tmp_path, warm_up=False, snapshot_on_shutdown=False, codebook_dtype="float16",
                     semantic_weight_dtype="float16")
    with ServiceThread(other) as svc, Client(svc.grpc_target, svc.http_url) as c:
        for sid, layout in (("packed", COMPACT), ("plain", {"codebook_dtype": "float32",
                                                             "semantic_weight_dtype": "float32"})):
            s = svc.manager.get(sid)
            assert s.recovery["snapshot"] is not None if snapshot else s.recovery["replayed"] == len(FRAMES)
            assert {n: getattr(s.mapper.config, n) for n in SESSION_MAP_CONFIG} == layout
            assert dict(c.stub.GetSession(pb.GetSessionRequest(session_id=sid)).map_config) == layout
            assert c.session(sid).query(embedding=emb.tolist(), top_k=20)["queries"] == before[sid]
        assert isinstance(svc.manager.get("packed").mapper.gaussians().codebook, PackedCodebook)
        c.create_session("new")   # a new session gets the new settings
        assert svc.manager.get("new").map_config == {"codebook_dtype": "float16", "semantic_weight_dtype": "float16"}


def test_a_corrupt_map_config_in_the_session_file_is_ignored(tmp_path):
    path = tmp_path / SESSION_FILE
    for bad in ({"codebook_dtype": "int99"}, {"cache_length": "2"}, "int11", [1]):
        path.write_text(json.dumps({"session_id": "s", "map_config": bad}))
        assert _read_session_file(path, "s")["map_config"] == {}
    path.write_text(json.dumps({"session_id": "s"}))   # an older server's file: the server's layout
    assert _read_session_file(path, "s")["map_config"] == {}
    path.write_text(json.dumps({"session_id": "s", "map_config": COMPACT}))
    assert _read_session_file(path, "s")["map_config"] == COMPACT


def test_a_compact_session_answers_as_the_engine_does(tmp_path):
    """The server's compact layout (settings, with the warm-up on it): its answers are the engine's with the
    same MapConfig, row for row; a float32 session (the per-session override) answers within the
    packed codebook's error, and holds more semantic bytes."""
    ref = OnlineMapper(MapConfig(**COMPACT))
    for msg in FRAMES:
        ref.add_frame(decode_frame(msg, 1 << 24))
    st = settings(tmp_path, codebook_dtype="int11", semantic_weight_dtype="uint8")
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        assert svc.service.warmup_report.num_gaussians > 0   # the warm-up ran on the compact layout
        c.create_session("compact")
        c.create_session("exact", map_config={"codebook_dtype": "float32", "semantic_weight_dtype": "float32"})
        for sid in ("compact", "exact"):
            stream(c, sid)
        info = {sid: c.session(sid).stats() for sid in ("compact", "exact")}
        assert info["compact"]["map_config"] == COMPACT
        assert info["compact"]["num_gaussians"] == info["exact"]["num_gaussians"] == len(ref)
        assert info["compact"]["semantic_memory_bytes"] == ref.stats()["memory"]["semantic_bytes"]
        assert info["compact"]["semantic_memory_bytes"] < info["exact"]["semantic_memory_bytes"] / 2
        assert info["compact"]["resident_bytes"] < info["exact"]["resident_bytes"]
        emb = unit_rows(4, 3)
        got = c.session("compact").query(embedding=emb.tolist(), top_k=50)["queries"]
        exact = c.session("exact").query(embedding=emb.tolist(), top_k=50)["queries"]
        want = ref.top_k(emb, 50)
        for q in range(len(emb)):
            assert [t["index"] for t in got[q]["top"]] == want.rows[q].tolist()
            np.testing.assert_allclose([t["score"] for t in got[q]["top"]], want.scores[q].numpy(), rtol=0, atol=1e-6)
            compact_scores = np.array([t["score"] for t in got[q]["top"]])
            exact_scores = np.array([t["score"] for t in exact[q]["top"]])
            assert np.abs(compact_scores - exact_scores).max() < 2e-2   # ranked alike, within the rounding
        assert any(t != u for q in range(len(emb)) for t, u in zip(got[q]["top"], exact[q]["top"], strict=True))


def test_the_memory_cap_counts_the_layout(tmp_path):
    """--session-memory-mb compares what the layout holds: under a cap between the compact map and the
    float32 one, the float32 session refuses its next frame and the compact one takes it."""
    probe = {}
    with ServiceThread(settings(tmp_path / "probe", warm_up=False, snapshot_on_shutdown=False)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        for sid, layout in (("compact", COMPACT), ("exact", None)):
            c.create_session(sid, map_config=layout)
            stream(c, sid, FRAMES[:3])
            probe[sid] = c.session(sid).stats()["resident_bytes"]
    assert probe["compact"] < probe["exact"]
    cap_mb = (probe["compact"] + probe["exact"]) / 2 / 2**20
    with ServiceThread(settings(tmp_path / "capped", warm_up=False, session_memory_mb=cap_mb,
                                snapshot_on_shutdown=False)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        for sid, layout in (("compact", COMPACT), ("exact", None)):
            c.create_session(sid, map_config=layout)
            stream(c, sid, FRAMES[:3])
        assert c.session("exact").stats()["memory_capped"] is True
        assert c.session("compact").stats()["memory_capped"] is False
        with pytest.raises(grpc.RpcError) as e:
            c.session("exact").add_frame(FRAMES[3])
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert c.session("compact").add_frame(FRAMES[3]).status == pb.FrameAck.STATUS_APPLIED


def test_cli_stream_creates_a_session_in_the_chosen_layout(tmp_path, redkitchen_dir, capsys):
    from embodiedsplat_client.cli import main

    with ServiceThread(settings(tmp_path, warm_up=False)) as svc:
        base = ["--grpc", svc.grpc_target, "--http", svc.http_url, "stream", str(redkitchen_dir), "--limit", "3",
                "--no-progress", "--json"]
        assert main([*base, "--map-config", "codebook_dtype=int11", "--map-config", "semantic_weight_dtype=uint8"]) == 0
        out = capsys.readouterr().out.splitlines()
        stats = json.loads(out[1])
        assert stats["session_id"] == out[0] and stats["map_config"] == COMPACT and stats["frames_processed"] == 3
        assert svc.manager.get(out[0]).mapper.config.codebook_dtype == "int11"
        assert main([*base, "--map-config", "codebook_dtype=int4"]) == 1   # the server's error, named
        err = capsys.readouterr().err
        assert "INVALID_ARGUMENT" in err and "map_config.codebook_dtype" in err and "'int4'" in err
        with pytest.raises(SystemExit):
            main([*base, "--map-config", "int11"])   # not NAME=VALUE: a usage error
