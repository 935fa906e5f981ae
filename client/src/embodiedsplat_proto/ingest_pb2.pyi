from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SessionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SESSION_STATE_UNSPECIFIED: _ClassVar[SessionState]
    SESSION_STATE_OPEN: _ClassVar[SessionState]
    SESSION_STATE_CLOSED: _ClassVar[SessionState]
    SESSION_STATE_EVICTED: _ClassVar[SessionState]
SESSION_STATE_UNSPECIFIED: SessionState
SESSION_STATE_OPEN: SessionState
SESSION_STATE_CLOSED: SessionState
SESSION_STATE_EVICTED: SessionState

class CreateSessionRequest(_message.Message):
    __slots__ = ("session_id", "name", "depth_source", "variant", "gravity", "map_config")
    class MapConfigEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SOURCE_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    MAP_CONFIG_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    name: str
    depth_source: str
    variant: str
    gravity: _containers.RepeatedScalarFieldContainer[float]
    map_config: _containers.ScalarMap[str, str]
    def __init__(self, session_id: _Optional[str] = ..., name: _Optional[str] = ..., depth_source: _Optional[str] = ..., variant: _Optional[str] = ..., gravity: _Optional[_Iterable[float]] = ..., map_config: _Optional[_Mapping[str, str]] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id", "snapshot")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SNAPSHOT_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    snapshot: bool
    def __init__(self, session_id: _Optional[str] = ..., snapshot: _Optional[bool] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "name", "state", "frames_received", "frames_processed", "keyframes", "num_gaussians", "codebook_size", "last_seq", "queue_depth", "last_error", "embedding_space", "session_state", "frames_rejected", "memory_bytes", "semantic_memory_bytes", "memory_cap_bytes", "memory_capped", "created_unix_s", "depth_source", "variant", "gravity", "map_config")
    class MapConfigEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    NUM_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    QUEUE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    LAST_ERROR_FIELD_NUMBER: _ClassVar[int]
    EMBEDDING_SPACE_FIELD_NUMBER: _ClassVar[int]
    SESSION_STATE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_REJECTED_FIELD_NUMBER: _ClassVar[int]
    MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    SEMANTIC_MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    MEMORY_CAP_BYTES_FIELD_NUMBER: _ClassVar[int]
    MEMORY_CAPPED_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_S_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SOURCE_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    MAP_CONFIG_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    name: str
    state: str
    frames_received: int
    frames_processed: int
    keyframes: int
    num_gaussians: int
    codebook_size: int
    last_seq: int
    queue_depth: int
    last_error: str
    embedding_space: str
    session_state: SessionState
    frames_rejected: int
    memory_bytes: int
    semantic_memory_bytes: int
    memory_cap_bytes: int
    memory_capped: bool
    created_unix_s: float
    depth_source: str
    variant: str
    gravity: _containers.RepeatedScalarFieldContainer[float]
    map_config: _containers.ScalarMap[str, str]
    def __init__(self, session_id: _Optional[str] = ..., name: _Optional[str] = ..., state: _Optional[str] = ..., frames_received: _Optional[int] = ..., frames_processed: _Optional[int] = ..., keyframes: _Optional[int] = ..., num_gaussians: _Optional[int] = ..., codebook_size: _Optional[int] = ..., last_seq: _Optional[int] = ..., queue_depth: _Optional[int] = ..., last_error: _Optional[str] = ..., embedding_space: _Optional[str] = ..., session_state: _Optional[_Union[SessionState, str]] = ..., frames_rejected: _Optional[int] = ..., memory_bytes: _Optional[int] = ..., semantic_memory_bytes: _Optional[int] = ..., memory_cap_bytes: _Optional[int] = ..., memory_capped: _Optional[bool] = ..., created_unix_s: _Optional[float] = ..., depth_source: _Optional[str] = ..., variant: _Optional[str] = ..., gravity: _Optional[_Iterable[float]] = ..., map_config: _Optional[_Mapping[str, str]] = ...) -> None: ...

class ColorImage(_message.Message):
    __slots__ = ("encoding", "data", "width", "height")
    class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ENCODING_UNSPECIFIED: _ClassVar[ColorImage.Encoding]
        ENCODING_JPEG: _ClassVar[ColorImage.Encoding]
        ENCODING_PNG: _ClassVar[ColorImage.Encoding]
        ENCODING_RAW_RGB8: _ClassVar[ColorImage.Encoding]
    ENCODING_UNSPECIFIED: ColorImage.Encoding
    ENCODING_JPEG: ColorImage.Encoding
    ENCODING_PNG: ColorImage.Encoding
    ENCODING_RAW_RGB8: ColorImage.Encoding
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    encoding: ColorImage.Encoding
    data: bytes
    width: int
    height: int
    def __init__(self, encoding: _Optional[_Union[ColorImage.Encoding, str]] = ..., data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class DepthImage(_message.Message):
    __slots__ = ("encoding", "data", "width", "height", "scale")
    class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ENCODING_UNSPECIFIED: _ClassVar[DepthImage.Encoding]
        ENCODING_PNG16: _ClassVar[DepthImage.Encoding]
        ENCODING_RAW_U16: _ClassVar[DepthImage.Encoding]
        ENCODING_RAW_F32: _ClassVar[DepthImage.Encoding]
    ENCODING_UNSPECIFIED: DepthImage.Encoding
    ENCODING_PNG16: DepthImage.Encoding
    ENCODING_RAW_U16: DepthImage.Encoding
    ENCODING_RAW_F32: DepthImage.Encoding
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    encoding: DepthImage.Encoding
    data: bytes
    width: int
    height: int
    scale: float
    def __init__(self, encoding: _Optional[_Union[DepthImage.Encoding, str]] = ..., data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., scale: _Optional[float] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ...) -> None: ...

class SuppliedPerception(_message.Message):
    __slots__ = ("instance_ids", "features", "num_instances", "dim", "embedding_space", "instance_ids_encoding", "features_encoding")
    class InstanceIdsEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        INSTANCE_IDS_ENCODING_UNSPECIFIED: _ClassVar[SuppliedPerception.InstanceIdsEncoding]
        INSTANCE_IDS_ENCODING_RAW_I32: _ClassVar[SuppliedPerception.InstanceIdsEncoding]
        INSTANCE_IDS_ENCODING_RAW_U8: _ClassVar[SuppliedPerception.InstanceIdsEncoding]
        INSTANCE_IDS_ENCODING_RAW_U16: _ClassVar[SuppliedPerception.InstanceIdsEncoding]
        INSTANCE_IDS_ENCODING_PNG: _ClassVar[SuppliedPerception.InstanceIdsEncoding]
    INSTANCE_IDS_ENCODING_UNSPECIFIED: SuppliedPerception.InstanceIdsEncoding
    INSTANCE_IDS_ENCODING_RAW_I32: SuppliedPerception.InstanceIdsEncoding
    INSTANCE_IDS_ENCODING_RAW_U8: SuppliedPerception.InstanceIdsEncoding
    INSTANCE_IDS_ENCODING_RAW_U16: SuppliedPerception.InstanceIdsEncoding
    INSTANCE_IDS_ENCODING_PNG: SuppliedPerception.InstanceIdsEncoding
    class FeaturesEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        FEATURES_ENCODING_UNSPECIFIED: _ClassVar[SuppliedPerception.FeaturesEncoding]
        FEATURES_ENCODING_F32: _ClassVar[SuppliedPerception.FeaturesEncoding]
        FEATURES_ENCODING_F16: _ClassVar[SuppliedPerception.FeaturesEncoding]
    FEATURES_ENCODING_UNSPECIFIED: SuppliedPerception.FeaturesEncoding
    FEATURES_ENCODING_F32: SuppliedPerception.FeaturesEncoding
    FEATURES_ENCODING_F16: SuppliedPerception.FeaturesEncoding
    INSTANCE_IDS_FIELD_NUMBER: _ClassVar[int]
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    NUM_INSTANCES_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    EMBEDDING_SPACE_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_IDS_ENCODING_FIELD_NUMBER: _ClassVar[int]
    FEATURES_ENCODING_FIELD_NUMBER: _ClassVar[int]
    instance_ids: bytes
    features: bytes
    num_instances: int
    dim: int
    embedding_space: str
    instance_ids_encoding: SuppliedPerception.InstanceIdsEncoding
    features_encoding: SuppliedPerception.FeaturesEncoding
    def __init__(self, instance_ids: _Optional[bytes] = ..., features: _Optional[bytes] = ..., num_instances: _Optional[int] = ..., dim: _Optional[int] = ..., embedding_space: _Optional[str] = ..., instance_ids_encoding: _Optional[_Union[SuppliedPerception.InstanceIdsEncoding, str]] = ..., features_encoding: _Optional[_Union[SuppliedPerception.FeaturesEncoding, str]] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("session_id", "seq", "timestamp_s", "intrinsics", "pose", "color", "depth", "perception")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_S_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    PERCEPTION_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    seq: int
    timestamp_s: float
    intrinsics: Intrinsics
    pose: _containers.RepeatedScalarFieldContainer[float]
    color: ColorImage
    depth: DepthImage
    perception: SuppliedPerception
    def __init__(self, session_id: _Optional[str] = ..., seq: _Optional[int] = ..., timestamp_s: _Optional[float] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., pose: _Optional[_Iterable[float]] = ..., color: _Optional[_Union[ColorImage, _Mapping]] = ..., depth: _Optional[_Union[DepthImage, _Mapping]] = ..., perception: _Optional[_Union[SuppliedPerception, _Mapping]] = ...) -> None: ...

class FrameAck(_message.Message):
    __slots__ = ("seq", "status", "code", "field", "error", "keyframe", "queue_depth", "num_gaussians", "codebook_size", "frames_processed", "processing_ms", "queue_wait_ms", "durable", "reference_only", "note")
    class Status(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATUS_UNSPECIFIED: _ClassVar[FrameAck.Status]
        STATUS_APPLIED: _ClassVar[FrameAck.Status]
        STATUS_SKIPPED: _ClassVar[FrameAck.Status]
        STATUS_REJECTED: _ClassVar[FrameAck.Status]
    STATUS_UNSPECIFIED: FrameAck.Status
    STATUS_APPLIED: FrameAck.Status
    STATUS_SKIPPED: FrameAck.Status
    STATUS_REJECTED: FrameAck.Status
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    QUEUE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    NUM_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    PROCESSING_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    DURABLE_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_ONLY_FIELD_NUMBER: _ClassVar[int]
    NOTE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    status: FrameAck.Status
    code: int
    field: str
    error: str
    keyframe: bool
    queue_depth: int
    num_gaussians: int
    codebook_size: int
    frames_processed: int
    processing_ms: float
    queue_wait_ms: float
    durable: bool
    reference_only: bool
    note: str
    def __init__(self, seq: _Optional[int] = ..., status: _Optional[_Union[FrameAck.Status, str]] = ..., code: _Optional[int] = ..., field: _Optional[str] = ..., error: _Optional[str] = ..., keyframe: _Optional[bool] = ..., queue_depth: _Optional[int] = ..., num_gaussians: _Optional[int] = ..., codebook_size: _Optional[int] = ..., frames_processed: _Optional[int] = ..., processing_ms: _Optional[float] = ..., queue_wait_ms: _Optional[float] = ..., durable: _Optional[bool] = ..., reference_only: _Optional[bool] = ..., note: _Optional[str] = ...) -> None: ...
