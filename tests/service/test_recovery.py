"""Crash recovery in process: the data dir as a crash leaves it (copied while the server runs, after the
acks) is restored by a new server to the map the first one had, bit for bit (CPU), from the newest
valid snapshot plus the frame log after it."""

from __future__ import annotations

import shutil

import pytest
from durability_helpers import frames_of, make_scene, state_diff
from embodiedsplat.io.snapshot import MAGIC
from embodiedsplat_client import Client
from embodiedsplat_server.app import ServiceThread
from svc_helpers import settings


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return frames_of(make_scene(tmp_path_factory.mktemp("scene") / "scene", 40))


def _crash_copy(src, dst):
    """What a kill -9 right now leaves on disk (every acknowledged record is written). A file the server
    deletes while it is copied (a log segment pruned after a snapshot) is left out, as a crash at that
    moment would leave it either whole or gone."""
    def copy_unless_gone(a, b):
        try:
            return shutil.copy2(a, b)
        except FileNotFoundError:
            return b

    shutil.copytree(src, dst, copy_function=copy_unless_gone)
    return dst


def _restored(data_dir, sid, **kw):
    with ServiceThread(settings(data_dir, snapshot_on_shutdown=False, **kw)) as svc:
        s = svc.manager.get(sid)
        return s.mapper.state_dict(), s.info()


def test_replay_of_the_log_alone_rebuilds_the_map_exactly(tmp_path, frames):
    with ServiceThread(settings(tmp_path / "a", snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("replay")
        acks = s.stream(frames).acks
        assert all(a.durable for a in acks) and s.info().last_seq == 39
        live = svc.manager.get("replay").mapper.state_dict()
        _crash_copy(tmp_path / "a", tmp_path / "b")
    state, info = _restored(tmp_path / "b", "replay")
    assert state_diff(live, state) == []
    assert info["last_seq"] == 39 and info["recovery"]["replayed"] == 40 and info["recovery"]["snapshot"] is None
    assert info["keyframes"] == sum(a.keyframe for a in acks)


def test_snapshot_plus_log_and_fallback_to_the_previous_snapshot(tmp_path, frames):
    with ServiceThread(settings(tmp_path / "a", snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("snaps")
        s.stream(frames[:15])
        assert s.snapshot()["applied_seq"] == 14
        s.stream(frames[15:25])
        assert s.snapshot()["applied_seq"] == 24
        s.stream(frames[25:])
        live = svc.manager.get("snaps").mapper.state_dict()
        _crash_copy(tmp_path / "a", tmp_path / "b")
        _crash_copy(tmp_path / "a", tmp_path / "c")
    state, info = _restored(tmp_path / "b", "snaps")
    assert state_diff(live, state) == []
    assert info["recovery"]["snapshot"] == f"snap-{25:020d}.snap" and info["recovery"]["replayed"] == 15
    # a bit flip in the newest snapshot: the previous one and a longer replay give the same map
    newest = tmp_path / "c" / "sessions" / "snaps" / f"snap-{25:020d}.snap"
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0x01
    newest.write_bytes(bytes(data))
    state, info = _restored(tmp_path / "c", "snaps")
    assert state_diff(live, state) == []
    assert info["recovery"]["snapshot"] == f"snap-{15:020d}.snap" and info["recovery"]["replayed"] == 25
    assert len(info["recovery"]["skipped_snapshots"]) == 1 and info["last_seq"] == 39


def test_background_snapshots_delete_covered_segments(tmp_path, frames):
    st = settings(tmp_path / "a", snapshot_every_s=0.5, snapshot_every_keyframes=3, log_segment_mb=0.05)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("bg")
        import time

        for i in range(0, 40, 5):
            s.stream(frames[i:i + 5])
            svc.manager.get("bg").wait_idle(10)
            # a background snapshot covers each chunk before the next (the snapshotter polls every 0.25 s:
            # a fast stream would otherwise end before the two kept snapshots are past the first segment)
            deadline = time.monotonic() + 60
            while svc.manager.get("bg").snapshot_seq < i + 4 and time.monotonic() < deadline:
                time.sleep(0.05)
        session = svc.manager.get("bg")
        assert session.snapshot_seq == 39        # background snapshots happened, the last covers everything
        live = session.mapper.state_dict()
        logs = sorted((tmp_path / "a" / "sessions" / "bg" / "log").iterdir())
        assert logs and logs[0].name != "00000000.seg"      # covered segments were deleted
        assert len(list((tmp_path / "a" / "sessions" / "bg").glob("snap-*.snap"))) <= 2
        _crash_copy(tmp_path / "a", tmp_path / "b")
    state, info = _restored(tmp_path / "b", "bg")
    assert state_diff(live, state) == [] and info["last_seq"] == 39


def test_restore_validates_what_it_reads(tmp_path, frames):
    root = tmp_path / "sessions"
    with ServiceThread(settings(tmp_path, snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        for sid in ("ok-1", "ok-2", "ok-3"):
            c.create_session(sid).stream(frames[:3])
        c.session("ok-1").snapshot()
    # a crafted snapshot whose header names another session, in a folder of its own
    evil = root / "evil"
    evil.mkdir()
    shutil.copy(next((root / "ok-1").glob("snap-*.snap")), evil / f"snap-{3:020d}.snap")
    (root / "..bad").mkdir()                                # not a session id: skipped
    (root / ".x.snap.1234.tmp").write_bytes(MAGIC + b"partial")   # a stale temp file: removed
    (root / "ok-1" / ".snap-x.tmp").write_bytes(b"partial")
    with ServiceThread(settings(tmp_path, max_sessions=3, snapshot_on_shutdown=False)) as svc:
        ids = sorted(svc.manager.sessions)
        assert len(ids) == 3 and "..bad" not in ids                # --max-sessions respected
        assert "evil" not in ids or svc.manager.get("evil").recovery["snapshot"] is None
        assert not (root / ".x.snap.1234.tmp").exists() and not (root / "ok-1" / ".snap-x.tmp").exists()
    with ServiceThread(settings(tmp_path, max_sessions=8, snapshot_on_shutdown=False)) as svc:
        evil_s = svc.manager.get("evil")
        assert evil_s.recovery["snapshot"] is None and evil_s.recovery["skipped_snapshots"]   # id mismatch
        assert svc.manager.get("ok-1").info()["last_seq"] == 2


def test_idle_sessions_are_unloaded_and_reloaded_transparently(tmp_path, frames):
    import time

    st = settings(tmp_path, idle_evict_s=0.5, snapshot_every_s=0, snapshot_every_keyframes=0)
    with ServiceThread(st) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("idle")
        s.stream(frames[:20])
        before = svc.manager.get("idle").mapper.state_dict()
        deadline = time.monotonic() + 20
        while "idle" in svc.manager.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "idle" not in svc.manager.sessions and "idle" in svc.manager.evicted   # memory freed
        assert s.info().last_seq == 19                                                # reloaded by the call
        assert state_diff(before, svc.manager.sessions["idle"].mapper.state_dict()) == []
        s.stream(frames, resume=True)                                                 # and it goes on
        assert s.info().last_seq == 39
        live = svc.manager.get("idle").mapper.state_dict()
    with ServiceThread(settings(tmp_path / "ref", snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        c.create_session("idle").stream(frames)
        assert state_diff(svc.manager.get("idle").mapper.state_dict(), live) == []


def test_segment_indexes_never_go_back_after_every_segment_was_deleted(tmp_path, frames):
    st = dict(snapshot_every_s=0, snapshot_every_keyframes=0, snapshot_on_shutdown=False)
    log_dir = tmp_path / "a" / "sessions" / "seg" / "log"
    with ServiceThread(settings(tmp_path / "a", **st)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("seg")
        s.stream(frames[:10])
        s.snapshot()
        s.stream(frames[10:20])
        s.snapshot()
    for seg in log_dir.glob("*.seg"):    # every frame is in both snapshots' coverage or the newest's: the
        seg.unlink()                     # log may be empty (as after a repair that dropped a damaged tail)
    with ServiceThread(settings(tmp_path / "a", **st)) as svc, Client(svc.grpc_target, svc.http_url) as c:
        s = c.session("seg")
        s.stream(frames, resume=True)    # new segments after a restart...
        s.snapshot()                     # ...are not pruned by the older snapshot's coverage
        live = svc.manager.get("seg").mapper.state_dict()
        _crash_copy(tmp_path / "a", tmp_path / "b")
    newest = tmp_path / "b" / "sessions" / "seg" / f"snap-{40:020d}.snap"
    newest.write_bytes(newest.read_bytes()[:-10])          # truncated newest snapshot
    state, info = _restored(tmp_path / "b", "seg")
    assert info["recovery"]["snapshot"] == f"snap-{20:020d}.snap" and info["recovery"]["replayed"] == 20
    assert state_diff(live, state) == []


def test_flat_snapshots_of_the_previous_version_are_migrated(tmp_path, frames):
    """``sessions/<id>.snap`` (and ``<key digest>.<id>.snap``), as the version before the frame log wrote
    them, become session folders at start: the map, the name, the owner and the resume point survive."""
    from embodiedsplat.io.snapshot import save_snapshot
    from embodiedsplat_server.sessions import key_owner

    with ServiceThread(settings(tmp_path / "a", snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        c.create_session("old").stream(frames[:12])
        live = svc.manager.get("old").mapper.state_dict()
    root = tmp_path / "b" / "sessions"
    root.mkdir(parents=True)
    counters = {"frames_received": 12, "frames_processed": 12, "frames_rejected": 0, "keyframes": 3,
                "last_seq": 11, "last_error": ""}
    owner = key_owner("k1")
    for stem, sid, own in (("old", "old", ""), (f"{owner}.kept", "kept", owner)):
        save_snapshot(root / f"{stem}.snap", live, {"session_id": sid, "name": f"n-{sid}", "owner": own,
                                                    "created": 1.0, "counters": counters, "saved": 2.0})
    (root / "broken.snap").write_bytes(b"not a snapshot")       # left as it is, never deleted
    state, info = _restored(tmp_path / "b", "old")
    assert state_diff(live, state) == [] and info["last_seq"] == 11 and info["name"] == "n-old"
    assert not (root / "old.snap").exists() and list((root / "old").glob("snap-*.snap"))
    assert (root / "broken.snap").read_bytes() == b"not a snapshot"
    with ServiceThread(settings(tmp_path / "b", api_keys=["k1"], snapshot_on_shutdown=False)) as svc:
        kept = svc.manager.get("kept", "k1")
        assert kept.owner == owner and kept.name == "n-kept" and state_diff(live, kept.mapper.state_dict()) == []


def test_counters_are_exact_after_a_crash_with_frames_refused_before_the_log(tmp_path, frames, monkeypatch):
    """``frames_received`` / ``frames_processed`` / ``frames_rejected`` / ``keyframes`` / ``last_seq`` after
    recovery equal the live ones, with frames refused before reaching the log: invalid frames (a note at
    their seq) and frames refused while the log could not be written (injected EROFS; counted by the note
    written with the next record, also across a snapshot taken meanwhile). From a snapshot plus the log,
    and from the log alone."""
    from embodiedsplat_client import pb
    from embodiedsplat_server import faults

    flag = tmp_path / "read-only"
    monkeypatch.setattr(faults, "PLAN", faults.FaultPlan(f"log-write:EROFS@{flag}"))

    def bad(seq):
        f = pb.Frame()
        f.CopyFrom(frames[seq])
        f.pose[3] = float("nan")
        return f

    keys = ("frames_received", "frames_processed", "frames_rejected", "keyframes", "last_seq")
    with ServiceThread(settings(tmp_path / "a", snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("count")
        assert not s.stream(frames[:5]).rejected
        assert [a.seq for a in s.stream([bad(5)] + frames[6:10]).rejected] == [5]
        for lo, hi in ((10, 13), (26, 28)):
            if lo == 26:
                assert not s.stream(frames[13:20]).rejected
                assert [a.seq for a in s.stream([bad(20)] + frames[21:26]).rejected] == [20]
            flag.touch()
            refused = s.stream(frames[lo:hi]).rejected
            assert [a.seq for a in refused] == list(range(lo, hi)) and "Read-only" in refused[0].error
            flag.unlink()
            if lo == 26:
                assert s.snapshot()["applied_seq"] == 25        # taken while 2 refusals are in no record
            assert not s.stream(frames[lo:hi]).rejected
        assert not s.stream(frames[28:]).rejected
        session = svc.manager.get("count")
        live = {k: getattr(session.counters, k) for k in keys}
        assert live == {"frames_received": 45, "frames_processed": 45, "frames_rejected": 7,
                        "keyframes": live["keyframes"], "last_seq": 39}
        live_map = session.mapper.state_dict()
        _crash_copy(tmp_path / "a", tmp_path / "b")
        _crash_copy(tmp_path / "a", tmp_path / "c")
    state, info = _restored(tmp_path / "b", "count")
    assert info["recovery"]["snapshot"] == f"snap-{26:020d}.snap" and info["recovery"]["replayed"] == 14
    assert {k: info[k] for k in keys} == live and state_diff(live_map, state) == []
    for snap in (tmp_path / "c" / "sessions" / "count").glob("snap-*.snap"):
        snap.unlink()
    state, info = _restored(tmp_path / "c", "count")
    assert info["recovery"]["snapshot"] is None and info["recovery"]["replayed"] == 38
    assert {k: info[k] for k in keys} == live and state_diff(live_map, state) == []


def test_snapshots_taken_while_frames_stream_in_hold_exactly_their_frames(tmp_path, frames, monkeypatch):
    """A snapshot copies the map's big tensors outside the session lock while frames go on changing the map
    (copy-on-write: a frame saves the old values of the rows it fuses into). The copy is slowed so that
    frames are fused during it. Each snapshot taken mid-stream must equal a fresh map fed exactly the
    frames up to its applied_seq (a frame fused into the copy, or missing from it, shows as a difference)."""
    import threading
    import time

    from embodiedsplat.io.snapshot import load_snapshot
    from embodiedsplat_server import sessions
    from embodiedsplat_server.codec import decode_record

    copy = sessions._copy_tensors

    nested = threading.local()

    def slow_copy(state):      # a wide window for frames to change the map mid-copy
        if getattr(nested, "depth", 0) == 0:   # _copy_tensors recurses through this name: sleep once per copy
            time.sleep(0.05)
        nested.depth = getattr(nested, "depth", 0) + 1
        try:
            return copy(state)
        finally:
            nested.depth -= 1

    monkeypatch.setattr(sessions, "_copy_tensors", slow_copy)

    with ServiceThread(settings(tmp_path, snapshot_every_s=0, snapshot_every_keyframes=0)) as svc, \
            Client(svc.grpc_target, svc.http_url) as c:
        s = c.create_session("mid")
        s.stream(frames[:2])
        session = svc.manager.get("mid")
        taken: dict[int, dict] = {}
        done = threading.Event()

        def snapshots():
            while not done.is_set() and len(taken) < 12:
                path = session.snapshot()
                state, meta = load_snapshot(path)
                taken[meta["applied_seq"]] = state
                session.info()            # a reader during the stream

        t = threading.Thread(target=snapshots)
        t.start()
        s.stream(frames[2:])
        done.set()
        t.join(120)
        mapper_factory = svc.manager.mapper_factory
    assert len(taken) >= 2
    fresh = mapper_factory()
    for seq, f in enumerate(frames):
        f.session_id = "mid"
        fresh.add_frame(decode_record(f.SerializeToString()))
        if seq in taken:
            assert state_diff(fresh.state_dict(), taken[seq]) == [], f"snapshot at seq {seq}"
