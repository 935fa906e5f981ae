"""The batcher's fill policy (``fill_ms``, ``--query-batch-fill-ms``): a leader waits for as many requests as the
session's last batch held (the clients of a closed loop coming back), bounded by the fill window; a lone client
and requests after an idle spell never wait. Deterministic: a fake session records each batch, and the test
watches the batcher's ``filling`` count instead of timing anything."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest
import torch
from embodiedsplat_server.batching import QueryBatcher
from embodiedsplat_server.settings import Settings
from pydantic import ValidationError

D = 8
BIG = 600_000.0   # ms: a window that never closes within a test (a wrong wait would hang, caught by join's deadline)


class FakeSession:
    """``lock`` + ``mapper.top_k`` (no query view): records the request ids of each batch (column 0 of each vector
    carries its request id) and answers row ``id`` for every column."""

    def __init__(self):
        self.lock = threading.Lock()
        self.batches: list[list[int]] = []
        self.mapper = SimpleNamespace(top_k=self.top_k, search_cache_bytes=lambda: 0)

    def top_k(self, emb, k, use_index=True):
        ids = emb[:, 0].round().to(torch.int64)
        self.batches.append(sorted(set(ids.tolist())))
        q = len(emb)
        return SimpleNamespace(rows=ids[:, None].repeat(1, k), scores=torch.ones(q, k), n_pos=torch.full((q,), k),
                               xyz=torch.zeros(q, k, 3), num_gaussians=1000, rows_scored=1000,
                               timings_ms={"index": 0.0, "score_select": 0.0, "gather": 0.0})


def vec(i: int, q: int = 1) -> torch.Tensor:
    """[q, D] distinct vectors of request ``i`` (its id in column 0)."""
    e = torch.zeros(q, D)
    e[:, 0] = i
    e[:, 1] = torch.arange(q, dtype=torch.float32)
    return e


def start(batcher, i, q=1, out=None):
    t = threading.Thread(target=lambda: out.__setitem__(i, batcher.run(vec(i, q), 3)), daemon=True)
    t.start()
    return t


def until(cond, what):
    deadline = time.monotonic() + 30
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for: {what}"
        time.sleep(0.001)


def join(*threads):
    for t in threads:
        t.join(30)
        assert not t.is_alive(), "a request never came back (it waited when it should not)"


def first_batch(batcher, ids, out):
    """Run requests ``ids`` as one batch: the first leads while the batcher's gate is held, the rest queue."""
    with batcher.gate:
        threads = [start(batcher, ids[0], out=out)]
        until(lambda: batcher._busy and not batcher._queue, "the leader took its batch")
        threads += [start(batcher, i, out=out) for i in ids[1:]]
        until(lambda: len(batcher._queue) == len(ids) - 1, "the others queued")
    join(threads[0])
    return threads[1:]


def test_a_leader_waits_for_the_requests_of_the_last_batch():
    s, out = FakeSession(), {}
    b = QueryBatcher(s, fill_ms=BIG)
    rest = first_batch(b, [1, 2, 3], out)     # [1] alone, then 2 and 3 queued behind it
    # 2 leads the next batch; 1 request (request 1) ran in the last batch and has not come back: 2 waits for it
    until(lambda: b.filling == 1, "the leader of [2, 3] waits for its batch to fill")
    assert s.batches == [[1]]
    t4 = start(b, 4, out=out)                 # request 1's client comes back
    join(*rest, t4)
    assert s.batches == [[1], [2, 3, 4]]      # one full batch, not [2, 3] then [4]
    assert out[2].timings_ms["batch_fill"] > 0 and out[2].timings_ms["batch_queries"] == 3
    assert out[1].timings_ms["batch_fill"] == 0      # the first batch: no demand yet
    # the 3 of that batch come back one by one: the first waits for the other two
    threads = [start(b, 5, out=out)]
    until(lambda: b.filling == 1, "the leader of the next batch waits")
    threads += [start(b, 6, out=out)]
    until(lambda: b._since == 2 and b.filling == 1, "the second request arrived, the leader waits on")
    assert len(s.batches) == 2                        # still short of the demand (3)
    threads += [start(b, 7, out=out)]
    join(*threads)
    assert s.batches[2] == [5, 6, 7] and all(out[i].rows[0, 0] == i for i in range(1, 8))


def test_a_lone_client_never_waits():
    s, out = FakeSession(), {}
    b = QueryBatcher(s, fill_ms=BIG)
    for i in range(1, 5):                      # one request at a time, each after the previous answer
        join(start(b, i, q=1 + i % 2, out=out))
        assert out[i].timings_ms["batch_fill"] == 0 and out[i].error is None
    assert s.batches == [[1], [2], [3], [4]] and b.filling == 0


def test_the_wait_ends_with_the_window_and_the_demand_follows():
    """A client that left: the wait ends with the window (``fill_ms`` after the last batch), the batch goes with
    whoever came, and the next request of the remaining client does not wait (the demand is now that batch's)."""
    s, out = FakeSession(), {}
    b = QueryBatcher(s, fill_ms=500)
    join(*first_batch(b, [1, 2, 3], out))      # [1], then [2, 3] once the window closed (request 1 never came back)
    assert s.batches == [[1], [2, 3]] and out[2].timings_ms["batch_fill"] > 0
    join(start(b, 4, out=out))                 # demand 2: 4 may wait for a second request, which never comes
    assert s.batches[-1] == [4]
    join(start(b, 5, out=out))                 # demand 1 (the last batch): no wait
    assert s.batches[-1] == [5] and out[5].timings_ms["batch_fill"] == 0


def test_no_wait_after_an_idle_spell_nor_for_a_full_queue():
    s, out = FakeSession(), {}
    b = QueryBatcher(s, fill_ms=20, max_columns=4)
    join(*first_batch(b, [1, 2, 3], out))      # demand 2 ([2, 3])
    time.sleep(0.05)                           # past the window of the last batch: its clients are not expected
    join(start(b, 4, out=out))
    assert s.batches[-1] == [4] and out[4].timings_ms["batch_fill"] == 0
    join(*first_batch(b, [5, 6], out))         # [5], then [6] (waits out its 20 ms window): demand 1 ...
    join(*first_batch(b, [7, 8, 9], out))      # ... [7], then [8, 9]: demand 2
    join(start(b, 10, q=4, out=out))           # 4 columns fill the queue alone (max_columns): no wait
    assert s.batches[-1] == [10] and out[10].timings_ms["batch_fill"] == 0 and out[10].rows.shape == (4, 3)


def test_the_window_stretches_to_the_last_batch_s_scoring_time():
    """A loaded machine slows the scoring and spreads the clients' returns alike: the window is ``fill_ms`` or the
    last batch's scoring time, whichever is longer (here 1 ms against a batch that scored for 2 s)."""
    class Slow(FakeSession):
        def top_k(self, emb, k, use_index=True):
            if not self.batches:
                time.sleep(2.0)
            return super().top_k(emb, k, use_index)

    s, out = Slow(), {}
    b = QueryBatcher(s, fill_ms=1)
    rest = first_batch(b, [1, 2, 3], out)      # [1] scores for 2 s
    until(lambda: b.filling == 1, "the leader of [2, 3] waits for request 1's client (a window of 2 s)")
    t4 = start(b, 4, out=out)
    join(*rest, t4)
    assert s.batches == [[1], [2, 3, 4]] and out[2].timings_ms["batch_fill"] > 0
    assert b._window_s < 1.0                   # [2, 3, 4] scored at once: the next window is ~1 ms again


def test_off_is_the_old_batcher():
    s, out = FakeSession(), {}
    b = QueryBatcher(s)                        # fill_ms=0: the next batch leaves at once, as before
    assert b.fill_s == 0
    join(*first_batch(b, [1, 2, 3], out))
    assert s.batches == [[1], [2, 3]] and out[2].timings_ms["batch_fill"] == 0


def test_fill_settings_are_validated():
    assert Settings().query_batch_fill_ms > 0
    for bad in (-1, 1001, float("nan")):
        with pytest.raises(ValidationError, match="query_batch_fill_ms"):
            Settings(query_batch_fill_ms=bad)
    for bad in (-1.0, float("inf"), float("nan"), True):
        with pytest.raises(ValueError, match="fill_ms"):
            QueryBatcher(FakeSession(), fill_ms=bad)


def test_an_error_reaches_only_its_request_in_a_filled_batch():
    class Failing(FakeSession):
        def top_k(self, emb, k, use_index=True):
            if (emb[:, 0] == 13).any():
                self.batches.append("failed")
                raise ValueError("bad request 13")
            return super().top_k(emb, k, use_index)

    s, out = Failing(), {}
    b = QueryBatcher(s, fill_ms=BIG)
    rest = first_batch(b, [1, 2, 13], out)
    until(lambda: b.filling == 1, "the leader of [2, 13] waits")
    join(*rest, start(b, 4, out=out))
    assert isinstance(out[13].error, ValueError) and "13" in str(out[13].error)
    assert all(out[i].error is None and out[i].rows[0, 0] == i for i in (1, 2, 4))
