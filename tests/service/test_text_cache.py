"""The server's text-embedding cache: bounded LRU per encoder, concurrent misses encoded in one batch,
answers independent of the batch, errors reach only the request whose text caused them."""

from __future__ import annotations

import threading
import time

import pytest
import torch
from embodiedsplat_server.text_cache import TextEmbeddingCache


class FakeEncoder:
    """A deterministic text encoder (a text's vector depends on that text alone), slow, counting calls."""

    dim = 16

    def __init__(self, bad: str | None = None, hold=None):
        self.bad, self.hold = bad, hold    # hold(): the first call waits for it (requests queue meanwhile)
        self.calls: list[list[str]] = []
        self.lock = threading.Lock()

    def encode_text(self, texts):
        with self.lock:
            self.calls.append(list(texts))
            first = len(self.calls) == 1
        if first and self.hold is not None:
            self.hold()
        if self.bad in texts:
            raise ValueError(f"cannot encode {self.bad!r}")
        out = []
        for t in texts:
            g = torch.Generator().manual_seed(sum(ord(c) * 31**i for i, c in enumerate(t)) % (2**31))
            v = torch.randn(self.dim, generator=g, dtype=torch.float64)
            out.append(v / v.norm())
        return torch.stack(out).float()


def _until(cond, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.001)


def test_hits_skip_the_encoder_and_answers_equal_a_direct_call():
    enc = FakeEncoder()
    cache = TextEmbeddingCache(enc, capacity=8)
    texts = ["chair", "a red mug", "chair", "table"]
    got = cache.encode(texts)
    assert torch.equal(got, torch.stack([enc.encode_text([t])[0] for t in texts]))
    n = len(enc.calls)
    again = cache.encode(["table", "chair"])
    assert len(enc.calls) == n and torch.equal(again, got[[3, 0]])   # all hits: no encoder call
    assert cache.hits >= 2 and cache.stats()["texts"] == 3


def test_the_lru_is_bounded_and_drops_the_least_recently_used():
    enc = FakeEncoder()
    cache = TextEmbeddingCache(enc, capacity=3)
    for t in ["a", "b", "c"]:
        cache.encode([t])
    cache.encode(["a"])              # a is now the most recently used
    cache.encode(["d"])              # evicts b
    assert len(cache) == 3
    calls = len(enc.calls)
    cache.encode(["a", "c", "d"])
    assert len(enc.calls) == calls   # still cached
    cache.encode(["b"])
    assert len(enc.calls) == calls + 1 and len(cache) == 3
    for i in range(100):
        cache.encode([f"prompt {i}"])
    assert len(cache) == 3
    none = TextEmbeddingCache(enc, capacity=0)   # batching only
    none.encode(["a"]), none.encode(["a"])
    assert len(none) == 0 and none.encoder_calls == 2


def test_concurrent_misses_share_an_encoder_call():
    cache = None
    enc = FakeEncoder(hold=lambda: _until(lambda: len(cache._queue) == 15))   # the 15 other requests queued
    cache = TextEmbeddingCache(enc, capacity=100)
    out: dict[int, torch.Tensor] = {}

    def ask(k):
        out[k] = cache.encode([f"word {k}", "shared"])

    first = threading.Thread(target=ask, args=(0,))
    first.start()
    _until(lambda: len(enc.calls) == 1)   # the first call is running: the next 15 requests queue behind it
    rest = [threading.Thread(target=ask, args=(k,)) for k in range(1, 16)]
    for t in rest:
        t.start()
    for t in [first, *rest]:
        t.join(10)
    # 17 distinct texts in 2 encoder calls (the first request's, then every text that queued meanwhile)
    assert len(enc.calls) == 2 and sum(len(c) for c in enc.calls) == 17
    for k in range(16):
        ref = enc.encode_text([f"word {k}", "shared"])
        assert torch.equal(out[k], ref)


def test_an_encoder_error_reaches_only_the_request_whose_text_caused_it():
    cache = None
    enc = FakeEncoder(bad="bad text", hold=lambda: _until(lambda: len(cache._queue) == 2))
    cache = TextEmbeddingCache(enc, capacity=100)
    res: dict[str, object] = {}

    def ask(name, texts):
        try:
            res[name] = cache.encode(texts)
        except ValueError as exc:
            res[name] = exc

    a = threading.Thread(target=ask, args=("lead", ["warm"]))
    a.start()
    _until(lambda: len(enc.calls) == 1)
    b = threading.Thread(target=ask, args=("bad", ["bad text"]))
    c = threading.Thread(target=ask, args=("good", ["good text"]))
    b.start(), c.start()
    for t in (a, b, c):
        t.join(10)
    assert isinstance(res["bad"], ValueError) and "bad text" in str(res["bad"])
    assert torch.equal(res["good"], enc.encode_text(["good text"]))
    assert "bad text" not in cache._lru and "good text" in cache._lru


def test_bad_arguments():
    with pytest.raises(ValueError):
        TextEmbeddingCache(FakeEncoder(), capacity=-1)
    assert TextEmbeddingCache(FakeEncoder()).encode([]).shape == (0, 16)


def test_ingest_threads_run_below_the_query_threads(tmp_path):
    import os
    import sys

    from embodiedsplat_server.mappers import NoopMapper
    from embodiedsplat_server.sessions import SessionManager
    from svc_helpers import settings

    if not sys.platform.startswith("linux"):
        pytest.skip("per-thread niceness is a Linux feature")
    manager = SessionManager(settings(tmp_path, ingest_nice=4), NoopMapper)
    try:
        s = manager.create("nice")
        base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        if base + 4 > 19:
            pytest.skip("this process already runs at the lowest priority")
        _until(lambda: s.worker.native_id is not None)
        worker = s.worker.native_id
        _until(lambda: os.getpriority(os.PRIO_PROCESS, worker) != base)
        assert os.getpriority(os.PRIO_PROCESS, worker) == min(19, base + 4)
        seen = manager.decode_pool.submit(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id())).result()
        assert seen == min(19, base + 4)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base   # this thread untouched
    finally:
        manager.shutdown()


def test_a_pinned_vocabulary_survives_the_lru_and_is_encoded_in_batches():
    enc = FakeEncoder()
    cache = TextEmbeddingCache(enc, capacity=2, max_batch=2)
    vocab = ["chair", "table", "lamp", "sofa", "mug"]
    assert cache.pin(vocab + ["chair"]) == 5          # duplicates once
    assert [len(c) for c in enc.calls] == [2, 2, 1]   # batches of max_batch
    cache.encode([f"other {i}" for i in range(6)])    # fills and churns the LRU of 2
    n = len(enc.calls)
    got = cache.encode(list(reversed(vocab)))
    assert len(enc.calls) == n                        # every vocabulary prompt a hit
    assert torch.equal(got, torch.stack([enc.encode_text([t])[0] for t in reversed(vocab)]))
    assert cache.stats()["pinned"] == 5 and cache.stats()["texts"] == 2


def test_the_encoder_runs_with_the_thread_count_of_the_cache_maker():
    """A request thread whose torch count a numba kernel moved (threads.py) encodes with the process's count."""
    seen = []

    class Counting(FakeEncoder):
        def encode_text(self, texts):
            seen.append(torch.get_num_threads())
            return super().encode_text(texts)

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        cache = TextEmbeddingCache(Counting(), capacity=8)

        def request():
            torch.set_num_threads(2)   # what numba's OpenMP layer does to a thread that ran a parallel kernel
            cache.encode(["chair"])

        t = threading.Thread(target=request)
        t.start()
        t.join(30)
        assert seen == [1]
    finally:
        torch.set_num_threads(before)


class _Perception(FakeEncoder):
    """Enough of a perception backend for a server that is never sent a frame."""

    space = "fake-text"
    dim = 16


@pytest.fixture()
def vocab_server(tmp_path):
    from embodiedsplat_server.app import ServiceThread
    from svc_helpers import settings

    vocab_file = tmp_path / "vocab.txt"
    vocab_file.write_text("# indoor objects\nchair\n\ncoffee mug, white\nchair\n")
    st = settings(tmp_path, warm_up=False, text_vocabulary=["lamp", "sofa"], text_vocabulary_file=vocab_file,
                  max_texts=4)
    enc = _Perception()
    with ServiceThread(st, perception=enc) as svc:
        yield svc, enc


def test_the_server_vocabulary_is_encoded_before_ready_and_a_session_vocabulary_at_creation(vocab_server):
    import httpx

    svc, enc = vocab_server
    cache = svc.manager.text_cache
    assert svc.service.settings.text_vocabulary == ["lamp", "sofa", "chair", "coffee mug, white"]
    assert cache.stats()["pinned"] == 4 and sorted(t for c in enc.calls for t in c) == \
        ["chair", "coffee mug, white", "lamp", "sofa"]
    r = httpx.post(svc.http_url + "/v1/sessions", json={"vocabulary": ["bed", "lamp", "bed"]})
    assert r.status_code == 201, r.text
    _until(lambda: cache.stats()["texts"] == 1)        # "bed" (lamp is pinned), in the background
    assert [t for c in enc.calls for t in c].count("bed") == 1
    # validated and capped like query texts; nothing is created then
    n = len(svc.manager.list())
    for bad, field in ((["a"] * 5, "vocabulary"), (["x" * 1001], "vocabulary[0]"), (["a\x00b"], "vocabulary[0]")):
        r = httpx.post(svc.http_url + "/v1/sessions", json={"vocabulary": bad})
        assert r.status_code == 422 and field in r.text, r.text
    assert len(svc.manager.list()) == n


def test_a_server_vocabulary_is_validated_at_start(tmp_path):
    from pydantic import ValidationError

    from embodiedsplat_server.settings import Settings

    with pytest.raises(ValidationError, match="max_vocabulary"):
        Settings(text_vocabulary=[f"t{i}" for i in range(5)], max_vocabulary=4)
    with pytest.raises(ValidationError, match="max_text_chars"):
        Settings(text_vocabulary=["x" * 20], max_text_chars=10)
    with pytest.raises(ValidationError, match="cannot read"):
        Settings(text_vocabulary_file=tmp_path / "missing.txt")
    assert Settings(text_vocabulary=[" ", "a", "a"]).text_vocabulary == ["a"]


def test_a_vocabulary_needs_a_text_encoder(tmp_path):
    import httpx

    from embodiedsplat.errors import ConfigError
    from embodiedsplat_server.app import ServiceThread
    from svc_helpers import settings

    with ServiceThread(settings(tmp_path / "a", warm_up=False)) as svc:   # --perception supplied
        r = httpx.post(svc.http_url + "/v1/sessions", json={"vocabulary": ["chair"]})
        assert r.status_code == 409 and "vocabulary" in r.text
    with pytest.raises(ConfigError, match="text-vocabulary"):
        with ServiceThread(settings(tmp_path / "b", warm_up=False, text_vocabulary=["chair"])):
            pass
