"""One settings object: environment variables ``EMBODIEDSPLAT_*`` and command-line flags (flags win)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Service configuration. Every field is ``EMBODIEDSPLAT_<NAME>`` in the environment and
    ``--<name-with-dashes>`` on the command line (lists: comma-separated)."""

    model_config = SettingsConfigDict(env_prefix="EMBODIEDSPLAT_", extra="ignore")

    # loopback unless told otherwise: with api_keys empty the service has no authentication
    grpc_host: str = Field("127.0.0.1", description="gRPC bind address (0.0.0.0: all interfaces)")
    grpc_port: int = Field(50051, description="gRPC port (0 = pick a free one)")
    http_host: str = Field("127.0.0.1", description="REST bind address (0.0.0.0: all interfaces)")
    http_port: int = Field(8080, description="REST port (0 = pick a free one)")
    data_dir: Path = Field(Path("./embodiedsplat-data"), description="snapshots and exports live here")
    device: str = Field("cpu", description="torch device of the maps (one process per GPU)")
    perception: str = Field(
        "conse", description="perception backend for frames without supplied perception "
        "(conse: ConSE on segment crops + the geometric structure prior, docs/perception.md; conse-dense, "
        "conse-crops, clip, siglip, supplied; 'supplied' = none, frames must carry perception; "
        "clip / siglip need --perception-model-path)"
    )
    mapper: Literal["engine", "noop", "noop-decode-all"] = Field(
        "engine", description="'noop' skips mapping but runs the keyframe test, so only keyframes are decoded; "
        "'noop-decode-all' decodes every frame (ingest benchmarks)")
    codebook_dtype: Literal["float32", "float16", "int8", "int9", "int10", "int11", "int12"] = Field(
        "float32", description="storage of a new session's codebook (MapConfig.codebook_dtype): float32, float16, or "
        "int8 .. int12, N-bit codes of each entry after a fixed rotation read in place by queries (int11 with "
        "--semantic-weight-dtype uint8: the compact layout, 63.6 MB of semantics at paper scale instead of 154.7 MB, "
        "max score error 1.2e-3; docs/service.md \"Semantic storage layout\"); a session may choose its own at CreateSession "
        "(map_config)")
    semantic_weight_dtype: Literal["float32", "float16", "uint8"] = Field(
        "float32", description="storage of a new session's weight cache (MapConfig.semantic_weight_dtype): float32, "
        "float16, or uint8 (quantised weights, int16 entry ids while the codebook holds <= 32,767 entries, float16 "
        "fusion scale); a session may choose its own at CreateSession (map_config)")
    max_sessions: int = Field(16, ge=1, description="open sessions at most (RESOURCE_EXHAUSTED beyond)")
    queue_size: int = Field(8, ge=1, description="frames queued per session before the sender is stalled")
    max_message_mb: float = Field(64.0, gt=0, description="largest gRPC message (a frame) in MiB")
    max_image_pixels: int = Field(4096 * 4096, ge=4, description="largest decoded image (pixels)")
    session_memory_mb: float = Field(0.0, ge=0, description="map size cap per session in MiB (0 = none)")
    decode_threads: int = Field(4, ge=1, description="threads decoding JPEG / PNG frames")
    ingest_nice: int = Field(
        5, ge=0, le=19,
        description="OS niceness added to the ingest threads (session workers with their perception, the decode "
        "pool): on a busy machine queries are served first, and ingest still takes every idle cycle (0 = equal)",
    )
    torch_threads: int = Field(
        1, ge=0,
        description="torch intra-op threads of the process (0 = torch's default). Per-frame tensors are small and "
        "each session has its own worker thread, so 1 avoids OpenMP oversubscription; raise it for one busy session",
    )
    gil_switch_ms: float = Field(
        0.0, ge=0, le=100, allow_inf_nan=False,
        description="the process's GIL switch interval in ms (sys.setswitchinterval; 0 = Python's 5 ms). A thread "
        "that released the GIL for a syscall (a socket write, a log write) waits up to this long for a busy "
        "thread to give it back")
    max_render_pixels: int = Field(
        4096 * 4096, ge=1, description="largest rendered image (width x height) of POST .../render; "
        "each side is at most 4096 whatever this says"
    )
    query_index: bool = Field(
        True, description="CPU queries score only the Gaussians that hold a codebook entry close enough to reach "
        "the query's sampled threshold (an inverted entry -> Gaussians index, rebuilt when the map changed; 4 bytes "
        "per live cache slot, plus a float32 copy of a float16 codebook); the answers are the same either way"
    )
    query_index_after_s: float = Field(
        2.0, ge=0, allow_inf_nan=False,
        description="the entry index (--query-index) is built only once the map has not changed for this many "
        "seconds: under a live stream every keyframe is a new map, whose index would serve a few searches")
    query_snapshot: bool = Field(
        True, description="queries of a sparse CPU map search a copy of the map made after each keyframe, without "
        "the session lock (they never wait for a keyframe's fusion or perception, nor the writer for them); costs "
        "two copies of the centres and cache slots while the session is queried, refreshed per keyframe with the "
        "rows it changed (the codebook is shared)")
    query_yield_ms: float = Field(
        0.0, ge=0, le=10_000, allow_inf_nan=False,
        description="while a session's ingest queue holds more than --query-yield-depth frames, each query batch of "
        "that session first waits up to this long for the worker to catch up (0 = queries never wait for ingest: "
        "with --query-workers-ingesting the stream keeps a core anyway; e.g. 50 with --query-workers-ingesting 0)")
    query_yield_depth: int = Field(8, ge=0, description="ingest queue depth above which query batches yield to the "
                                   "stream (--query-workers-ingesting, --query-yield-ms)")
    query_workers_ingesting: int = Field(
        1, ge=0, le=64,
        description="scoring threads of a query batch while its session's ingest queue holds more than "
        "--query-yield-depth frames (a stream that fell behind; at most the engine's 2): the other core stays with the "
        "stream's perception and fusion, so it catches up without queries waiting for it (0 = the engine's default always)")
    query_batch_fill_ms: float = Field(
        50.0, ge=0, le=1000, allow_inf_nan=False,
        description="a query batch's leader waits up to this long (or the previous batch's scoring time, if longer) "
        "after the session's previous batch ended for as many requests as that batch held (the clients of a closed "
        "loop coming back), so that batches stay full instead of alternating big / small: a batch costs about the "
        "same for 2 columns as for 16. A lone client, the first request after an idle spell and requests queued "
        "behind a running batch never wait for it (0 = off)")
    query_answer_cache: int = Field(
        256, ge=0, le=100_000,
        description="answers kept per session for its current map revision (queries of a sparse CPU map through the "
        "query view): the same request (vectors or texts, top_k, boxes) asked again before the map changes is "
        "answered without a search, with the same answer; answers of more than 1024 ranked rows are not kept (0 = off)")
    render_threads: int = Field(2, ge=1, description="renders running at once (more requests wait)")
    render_memory_mb: float = Field(
        1024.0, gt=0, allow_inf_nan=False, description="per-request memory budget of a heatmap / labels render: 4 B x width x height x "
        "(2 classes + 4 topk) must fit (413 beyond); rgb / depth renders are bounded by max_render_pixels"
    )
    max_body_bytes: int = Field(16 * 2**20, ge=1024, description="largest REST request body (413 beyond, "
                                "before it is parsed)")
    max_text_chars: int = Field(1000, ge=1, description="longest query / class text in characters (422 beyond)")
    max_texts: int = Field(256, ge=1, description="texts per query (422 beyond)")
    text_cache_size: int = Field(4096, ge=0, le=1_000_000,
                                 description="query texts whose embeddings are kept (LRU; 0 = none)")
    text_vocabulary: list[str] = Field(
        default_factory=list, description="query prompts encoded at start (before /readyz says ready) and kept "
        "outside the text cache's LRU: their first queries skip the text encoder (comma-separated; prompts with "
        "commas: --text-vocabulary-file)")
    text_vocabulary_file: Path | None = Field(None, description="file of query prompts to encode at start, one per "
                                              "line (blank lines and # comments skipped), added to text_vocabulary")
    max_vocabulary: int = Field(4096, ge=0, le=100_000, description="prompts in text_vocabulary (with the file) at "
                                "most; a session's vocabulary at creation is capped by max_texts")
    max_classes: int = Field(1024, ge=1, description="class names per segment / labels render (422 beyond)")
    max_embedding_rows: int = Field(1024, ge=1, description="rows of a raw embedding matrix in query / segment / "
                                    "render (422 beyond)")
    world_bound_m: float = Field(1e4, gt=0, allow_inf_nan=False, description="frames whose pose translation is beyond +-this many "
                                 "metres on an axis are rejected (INVALID_ARGUMENT, field pose)")
    api_keys: list[str] = Field(default_factory=list, description="accepted API keys (empty = auth off)")
    api_keys_file: Path | None = Field(None, description="file of accepted API keys, one per line (# comments), "
                                       "added to api_keys (e.g. a mounted secret)")
    max_sessions_per_key: int = Field(8, ge=1, description="open sessions per API key at most (429 / "
                                      "RESOURCE_EXHAUSTED beyond; with api_keys only, max_sessions still caps all)")
    key_requests_per_s: float = Field(100.0, ge=0, allow_inf_nan=False, description="sustained REST requests + gRPC "
                                      "calls per second per API key (token bucket; 429 with Retry-After beyond; 0 = off)")
    key_burst: int = Field(200, ge=1, description="requests an idle API key may make at once (the bucket's size)")
    cors_origins: list[str] = Field(default_factory=list, description="allowed CORS origins")
    restore: bool = Field(True, description="restore the sessions snapshotted in data_dir at start")
    snapshot_on_shutdown: bool = Field(True, description="snapshot every open session on SIGTERM")
    drain_timeout_s: float = Field(60.0, ge=0, description="longest wait for queues to drain on shutdown")
    log_level: str = Field("info", description="logging level")

    # -- start-up: kernel cache, warm-up, perception weights ------------------------------------
    cache_dir: Path | None = Field(
        None, description="compiled numba kernels (numba/) and the perception's text-embedding cache "
        "(default: <data_dir>/cache; NUMBA_CACHE_DIR, when set, still names the kernel cache unless this is given)"
    )
    warm_up: bool = Field(
        True, description="before /readyz reports ready, run every request path once on a small synthetic map "
        "(compiles or loads the kernels, so the first real request is as fast as the tenth)"
    )
    perception_model_path: Path | None = Field(
        None, description="clip / siglip: a local directory holding the model saved with save_pretrained "
        "(required for those backends; nothing is fetched from a hub)"
    )

    @model_validator(mode="after")
    def _load_vocabulary(self):
        texts = [t.strip() for t in self.text_vocabulary]
        if self.text_vocabulary_file is not None:
            try:
                lines = Path(self.text_vocabulary_file).read_text(encoding="utf-8").splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"text_vocabulary_file {str(self.text_vocabulary_file)!r}: cannot read it ({exc})") from None
            texts += [t.strip() for t in lines if t.strip() and not t.lstrip().startswith("#")]
        texts = list(dict.fromkeys(t for t in texts if t))
        if len(texts) > self.max_vocabulary:
            raise ValueError(f"text_vocabulary: got {len(texts)} prompts, expected at most max_vocabulary = "
                             f"{self.max_vocabulary}")
        for i, t in enumerate(texts):
            if len(t) > self.max_text_chars or "\x00" in t or any(0xD800 <= ord(c) <= 0xDFFF for c in t):
                raise ValueError(f"text_vocabulary[{i}]: got {t[:40]!r} ({len(t)} characters), expected at most "
                                 f"max_text_chars = {self.max_text_chars} characters of valid text, no NUL")
        self.text_vocabulary = texts
        return self

    @model_validator(mode="after")
    def _load_key_file(self):
        if self.api_keys_file is not None:
            from .auth import read_key_file

            self.api_keys = list(dict.fromkeys([*self.api_keys, *read_key_file(self.api_keys_file)]))
        return self

    # -- durability: frame log, background snapshots, recovery (docs/service.md "Durability") --------------
    fsync: Literal["always", "batch", "off"] = Field(
        "batch", description="when an acknowledged frame's log record is on disk: 'always' fsyncs every frame, "
        "'batch' (group commit) one fsync for the frames written while the previous fsync ran, 'off' never (a process "
        "crash loses nothing, a power cut or kernel crash may lose the last ~30 s; acks say durable=false)"
    )
    fsync_batch_ms: float = Field(2.0, ge=0, le=1000, description="--fsync batch: after an idle spell, wait this "
                                  "long for more frames before the first fsync")
    log_segment_mb: float = Field(64.0, gt=0, description="a frame log segment is closed at this size")
    log_skipped_headers: bool = Field(False, description="log a frame that the keyframe test skips as its header "
                                      "only (pose, intrinsics, seq: about 0.2 KB instead of the frame's bytes, e.g. "
                                      "~128 KB for 7-Scenes with supplied perception as encode_frame sends it, 1.37 MB "
                                      "with raw int32 ids); recovery then runs the "
                                      "keyframe test on the header pose. Keep the keyframe settings unchanged "
                                      "across restarts with it on: a header cannot be decoded")
    snapshot_every_s: float = Field(
        300.0, ge=0, description="background snapshot of a changed session at least this often (0 = never)"
    )
    snapshot_every_keyframes: int = Field(
        200, ge=0, description="background snapshot after this many new keyframes (0 = never)"
    )
    idle_evict_s: float = Field(
        0.0, ge=0, description="snapshot and unload a session nobody used for this long; its next request "
        "reloads it (0 = never)"
    )

    @property
    def snapshot_dir(self) -> Path:
        return Path(self.data_dir) / "sessions"

    @property
    def export_dir(self) -> Path:
        return Path(self.data_dir) / "exports"

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 1024 * 1024)

    @property
    def cache_path(self) -> Path:
        """Where compiled kernels and the perception's caches live: ``cache_dir`` or ``<data_dir>/cache``."""
        return Path(self.cache_dir) if self.cache_dir is not None else Path(self.data_dir) / "cache"


def parse_args(argv: list[str] | None = None) -> Settings:
    """Settings from the environment, overridden by flags given on the command line."""
    parser = argparse.ArgumentParser(prog="embodiedsplat-server", description="EmbodiedSplat streaming service")
    for name, info in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        ann = info.annotation
        if ann is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=info.description)
        else:
            parser.add_argument(flag, default=None, help=info.description)
    args = parser.parse_args(argv)
    overrides = {}
    for name, info in Settings.model_fields.items():
        value = getattr(args, name)
        if value is None:
            continue
        if info.annotation == list[str]:
            value = [v.strip() for v in value.split(",") if v.strip()]
        overrides[name] = value
    return Settings(**overrides)
