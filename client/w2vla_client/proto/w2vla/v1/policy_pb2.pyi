from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ErrorCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ERROR_CODE_UNSPECIFIED: _ClassVar[ErrorCode]
    INVALID_ARGUMENT: _ClassVar[ErrorCode]
    NOT_FOUND: _ClassVar[ErrorCode]
    RESOURCE_EXHAUSTED: _ClassVar[ErrorCode]
    UNAVAILABLE: _ClassVar[ErrorCode]
    UNAUTHENTICATED: _ClassVar[ErrorCode]
    FAILED_PRECONDITION: _ClassVar[ErrorCode]
    INTERNAL: _ClassVar[ErrorCode]
    DEADLINE_EXCEEDED: _ClassVar[ErrorCode]
ERROR_CODE_UNSPECIFIED: ErrorCode
INVALID_ARGUMENT: ErrorCode
NOT_FOUND: ErrorCode
RESOURCE_EXHAUSTED: ErrorCode
UNAVAILABLE: ErrorCode
UNAUTHENTICATED: ErrorCode
FAILED_PRECONDITION: ErrorCode
INTERNAL: ErrorCode
DEADLINE_EXCEEDED: ErrorCode

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class RTCRequest(_message.Message):
    __slots__ = ("delay_steps", "executed_steps", "prev_chunk_start_step", "mode", "max_guidance")
    DELAY_STEPS_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_STEPS_FIELD_NUMBER: _ClassVar[int]
    PREV_CHUNK_START_STEP_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    MAX_GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    delay_steps: int
    executed_steps: int
    prev_chunk_start_step: int
    mode: str
    max_guidance: float
    def __init__(self, delay_steps: _Optional[int] = ..., executed_steps: _Optional[int] = ..., prev_chunk_start_step: _Optional[int] = ..., mode: _Optional[str] = ..., max_guidance: _Optional[float] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("session_id", "step", "timestamp", "images", "state", "instruction", "wrist_history", "stateless", "rtc", "observe_only")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    class WristHistoryEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    WRIST_HISTORY_FIELD_NUMBER: _ClassVar[int]
    STATELESS_FIELD_NUMBER: _ClassVar[int]
    RTC_FIELD_NUMBER: _ClassVar[int]
    OBSERVE_ONLY_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    step: int
    timestamp: float
    images: _containers.MessageMap[str, Tensor]
    state: Tensor
    instruction: str
    wrist_history: _containers.MessageMap[str, Tensor]
    stateless: bool
    rtc: RTCRequest
    observe_only: bool
    def __init__(self, session_id: _Optional[str] = ..., step: _Optional[int] = ..., timestamp: _Optional[float] = ..., images: _Optional[_Mapping[str, Tensor]] = ..., state: _Optional[_Union[Tensor, _Mapping]] = ..., instruction: _Optional[str] = ..., wrist_history: _Optional[_Mapping[str, Tensor]] = ..., stateless: bool = ..., rtc: _Optional[_Union[RTCRequest, _Mapping]] = ..., observe_only: bool = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("queue_ms", "preprocess_ms", "vlm_ms", "wrist_encoder_ms", "predictor_adapter_ms", "action_head_ms", "postprocess_ms", "total_ms", "batch_size")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    VLM_MS_FIELD_NUMBER: _ClassVar[int]
    WRIST_ENCODER_MS_FIELD_NUMBER: _ClassVar[int]
    PREDICTOR_ADAPTER_MS_FIELD_NUMBER: _ClassVar[int]
    ACTION_HEAD_MS_FIELD_NUMBER: _ClassVar[int]
    POSTPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    preprocess_ms: float
    vlm_ms: float
    wrist_encoder_ms: float
    predictor_adapter_ms: float
    action_head_ms: float
    postprocess_ms: float
    total_ms: float
    batch_size: int
    def __init__(self, queue_ms: _Optional[float] = ..., preprocess_ms: _Optional[float] = ..., vlm_ms: _Optional[float] = ..., wrist_encoder_ms: _Optional[float] = ..., predictor_adapter_ms: _Optional[float] = ..., action_head_ms: _Optional[float] = ..., postprocess_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_size: _Optional[int] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("actions", "start_step", "timings", "server_time", "session_id", "request_id", "session_recreated")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    START_STEP_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    SERVER_TIME_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_RECREATED_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    start_step: int
    timings: StageTimings
    server_time: float
    session_id: str
    request_id: str
    session_recreated: bool
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., start_step: _Optional[int] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., server_time: _Optional[float] = ..., session_id: _Optional[str] = ..., request_id: _Optional[str] = ..., session_recreated: bool = ...) -> None: ...

class Metadata(_message.Message):
    __slots__ = ("model_id", "action_dim", "action_horizon", "control_hz", "image_size", "wrist_image_size", "main_views", "wrist_views", "required_views", "history_len", "history_stride", "state_dim", "server_version", "session_ttl_s", "max_sessions", "vlm_views")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    CONTROL_HZ_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    WRIST_IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAIN_VIEWS_FIELD_NUMBER: _ClassVar[int]
    WRIST_VIEWS_FIELD_NUMBER: _ClassVar[int]
    REQUIRED_VIEWS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LEN_FIELD_NUMBER: _ClassVar[int]
    HISTORY_STRIDE_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_TTL_S_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    VLM_VIEWS_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    action_dim: int
    action_horizon: int
    control_hz: float
    image_size: int
    wrist_image_size: int
    main_views: _containers.RepeatedScalarFieldContainer[str]
    wrist_views: _containers.RepeatedScalarFieldContainer[str]
    required_views: _containers.RepeatedScalarFieldContainer[str]
    history_len: int
    history_stride: int
    state_dim: int
    server_version: str
    session_ttl_s: float
    max_sessions: int
    vlm_views: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, model_id: _Optional[str] = ..., action_dim: _Optional[int] = ..., action_horizon: _Optional[int] = ..., control_hz: _Optional[float] = ..., image_size: _Optional[int] = ..., wrist_image_size: _Optional[int] = ..., main_views: _Optional[_Iterable[str]] = ..., wrist_views: _Optional[_Iterable[str]] = ..., required_views: _Optional[_Iterable[str]] = ..., history_len: _Optional[int] = ..., history_stride: _Optional[int] = ..., state_dim: _Optional[int] = ..., server_version: _Optional[str] = ..., session_ttl_s: _Optional[float] = ..., max_sessions: _Optional[int] = ..., vlm_views: _Optional[_Iterable[str]] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class SessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class Session(_message.Message):
    __slots__ = ("session_id", "next_step", "ttl_s")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NEXT_STEP_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    next_step: int
    ttl_s: float
    def __init__(self, session_id: _Optional[str] = ..., next_step: _Optional[int] = ..., ttl_s: _Optional[float] = ...) -> None: ...

class Empty(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "field", "expected", "got", "request_id", "session_id")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    EXPECTED_FIELD_NUMBER: _ClassVar[int]
    GOT_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    code: ErrorCode
    message: str
    field: str
    expected: str
    got: str
    request_id: str
    session_id: str
    def __init__(self, code: _Optional[_Union[ErrorCode, str]] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., expected: _Optional[str] = ..., got: _Optional[str] = ..., request_id: _Optional[str] = ..., session_id: _Optional[str] = ...) -> None: ...

class StreamResponse(_message.Message):
    __slots__ = ("chunk", "error")
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    chunk: ActionChunk
    error: Error
    def __init__(self, chunk: _Optional[_Union[ActionChunk, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...
