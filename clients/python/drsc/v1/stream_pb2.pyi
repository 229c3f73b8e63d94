from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ENCODING_PNG: _ClassVar[Encoding]
    ENCODING_JPEG: _ClassVar[Encoding]
    ENCODING_RAW_RGB8: _ClassVar[Encoding]
    ENCODING_PNG16: _ClassVar[Encoding]
    ENCODING_RAW_RGB16: _ClassVar[Encoding]

class DropPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DROP_POLICY_BLOCK: _ClassVar[DropPolicy]
    DROP_POLICY_DROP_OLDEST: _ClassVar[DropPolicy]
ENCODING_PNG: Encoding
ENCODING_JPEG: Encoding
ENCODING_RAW_RGB8: Encoding
ENCODING_PNG16: Encoding
ENCODING_RAW_RGB16: Encoding
DROP_POLICY_BLOCK: DropPolicy
DROP_POLICY_DROP_OLDEST: DropPolicy

class ClientMessage(_message.Message):
    __slots__ = ("config", "pair", "end")
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    PAIR_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    config: Config
    pair: Pair
    end: End
    def __init__(self, config: _Optional[_Union[Config, _Mapping]] = ..., pair: _Optional[_Union[Pair, _Mapping]] = ..., end: _Optional[_Union[End, _Mapping]] = ...) -> None: ...

class Config(_message.Message):
    __slots__ = ("frames", "times", "fps", "readout_us", "encoding", "drop_policy", "window", "method", "rig", "sync_offset", "estimate_sync_offset")
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    TIMES_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    READOUT_US_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DROP_POLICY_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    RIG_FIELD_NUMBER: _ClassVar[int]
    SYNC_OFFSET_FIELD_NUMBER: _ClassVar[int]
    ESTIMATE_SYNC_OFFSET_FIELD_NUMBER: _ClassVar[int]
    frames: int
    times: Times
    fps: float
    readout_us: float
    encoding: Encoding
    drop_policy: DropPolicy
    window: int
    method: str
    rig: str
    sync_offset: float
    estimate_sync_offset: bool
    def __init__(self, frames: _Optional[int] = ..., times: _Optional[_Union[Times, _Mapping]] = ..., fps: _Optional[float] = ..., readout_us: _Optional[float] = ..., encoding: _Optional[_Union[Encoding, str]] = ..., drop_policy: _Optional[_Union[DropPolicy, str]] = ..., window: _Optional[int] = ..., method: _Optional[str] = ..., rig: _Optional[str] = ..., sync_offset: _Optional[float] = ..., estimate_sync_offset: _Optional[bool] = ...) -> None: ...

class Times(_message.Message):
    __slots__ = ("times",)
    TIMES_FIELD_NUMBER: _ClassVar[int]
    times: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, times: _Optional[_Iterable[float]] = ...) -> None: ...

class Pair(_message.Message):
    __slots__ = ("seq", "capture_ts_ns", "t2b", "b2t")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TS_NS_FIELD_NUMBER: _ClassVar[int]
    T2B_FIELD_NUMBER: _ClassVar[int]
    B2T_FIELD_NUMBER: _ClassVar[int]
    seq: int
    capture_ts_ns: int
    t2b: bytes
    b2t: bytes
    def __init__(self, seq: _Optional[int] = ..., capture_ts_ns: _Optional[int] = ..., t2b: _Optional[bytes] = ..., b2t: _Optional[bytes] = ...) -> None: ...

class End(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerMessage(_message.Message):
    __slots__ = ("ready", "frame", "pair_done", "dropped", "error", "credit", "sync_estimate")
    READY_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    PAIR_DONE_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    CREDIT_FIELD_NUMBER: _ClassVar[int]
    SYNC_ESTIMATE_FIELD_NUMBER: _ClassVar[int]
    ready: Ready
    frame: Frame
    pair_done: PairDone
    dropped: Dropped
    error: Error
    credit: Credit
    sync_estimate: SyncEstimate
    def __init__(self, ready: _Optional[_Union[Ready, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ..., pair_done: _Optional[_Union[PairDone, _Mapping]] = ..., dropped: _Optional[_Union[Dropped, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., credit: _Optional[_Union[Credit, _Mapping]] = ..., sync_estimate: _Optional[_Union[SyncEstimate, _Mapping]] = ...) -> None: ...

class Ready(_message.Message):
    __slots__ = ("window", "model", "max_frames", "method", "rig", "sync_offset")
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    RIG_FIELD_NUMBER: _ClassVar[int]
    SYNC_OFFSET_FIELD_NUMBER: _ClassVar[int]
    window: int
    model: str
    max_frames: int
    method: str
    rig: bool
    sync_offset: float
    def __init__(self, window: _Optional[int] = ..., model: _Optional[str] = ..., max_frames: _Optional[int] = ..., method: _Optional[str] = ..., rig: _Optional[bool] = ..., sync_offset: _Optional[float] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("seq", "index", "time", "timestamp_ns", "offset_us", "width", "height", "encoding", "image")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIME_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    OFFSET_US_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    index: int
    time: float
    timestamp_ns: int
    offset_us: float
    width: int
    height: int
    encoding: Encoding
    image: bytes
    def __init__(self, seq: _Optional[int] = ..., index: _Optional[int] = ..., time: _Optional[float] = ..., timestamp_ns: _Optional[int] = ..., offset_us: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., encoding: _Optional[_Union[Encoding, str]] = ..., image: _Optional[bytes] = ...) -> None: ...

class PairDone(_message.Message):
    __slots__ = ("seq", "frames", "engine_ms", "realigned", "sync_offset")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    ENGINE_MS_FIELD_NUMBER: _ClassVar[int]
    REALIGNED_FIELD_NUMBER: _ClassVar[int]
    SYNC_OFFSET_FIELD_NUMBER: _ClassVar[int]
    seq: int
    frames: int
    engine_ms: float
    realigned: Realignment
    sync_offset: float
    def __init__(self, seq: _Optional[int] = ..., frames: _Optional[int] = ..., engine_ms: _Optional[float] = ..., realigned: _Optional[_Union[Realignment, _Mapping]] = ..., sync_offset: _Optional[float] = ...) -> None: ...

class SyncEstimate(_message.Message):
    __slots__ = ("offset", "adopted", "pairs", "spread", "message")
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    ADOPTED_FIELD_NUMBER: _ClassVar[int]
    PAIRS_FIELD_NUMBER: _ClassVar[int]
    SPREAD_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    offset: float
    adopted: bool
    pairs: int
    spread: float
    message: str
    def __init__(self, offset: _Optional[float] = ..., adopted: _Optional[bool] = ..., pairs: _Optional[int] = ..., spread: _Optional[float] = ..., message: _Optional[str] = ...) -> None: ...

class Realignment(_message.Message):
    __slots__ = ("tx_px", "ty_px", "scale", "rotation_deg", "pooled")
    TX_PX_FIELD_NUMBER: _ClassVar[int]
    TY_PX_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    ROTATION_DEG_FIELD_NUMBER: _ClassVar[int]
    POOLED_FIELD_NUMBER: _ClassVar[int]
    tx_px: float
    ty_px: float
    scale: float
    rotation_deg: float
    pooled: bool
    def __init__(self, tx_px: _Optional[float] = ..., ty_px: _Optional[float] = ..., scale: _Optional[float] = ..., rotation_deg: _Optional[float] = ..., pooled: _Optional[bool] = ...) -> None: ...

class Dropped(_message.Message):
    __slots__ = ("seq", "reason")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    seq: int
    reason: str
    def __init__(self, seq: _Optional[int] = ..., reason: _Optional[str] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("seq", "code", "message")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    code: str
    message: str
    def __init__(self, seq: _Optional[int] = ..., code: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...

class Credit(_message.Message):
    __slots__ = ("credits",)
    CREDITS_FIELD_NUMBER: _ClassVar[int]
    credits: int
    def __init__(self, credits: _Optional[int] = ...) -> None: ...
