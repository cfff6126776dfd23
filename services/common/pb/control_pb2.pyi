from . import bus_pb2 as _bus_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class AssignRequest(_message.Message):
    __slots__ = ("env",)
    class EnvEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    ENV_FIELD_NUMBER: _ClassVar[int]
    env: _containers.ScalarMap[str, str]
    def __init__(self, env: _Optional[_Mapping[str, str]] = ...) -> None: ...

class AssignReply(_message.Message):
    __slots__ = ("assigned", "message")
    ASSIGNED_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    assigned: bool
    message: str
    def __init__(self, assigned: _Optional[bool] = ..., message: _Optional[str] = ...) -> None: ...

class ConfigureRequest(_message.Message):
    __slots__ = ("params",)
    class ParamsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    params: _containers.ScalarMap[str, str]
    def __init__(self, params: _Optional[_Mapping[str, str]] = ...) -> None: ...

class ConfigureReply(_message.Message):
    __slots__ = ("applied", "message", "params")
    class ParamsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    APPLIED_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    applied: bool
    message: str
    params: _containers.ScalarMap[str, str]
    def __init__(self, applied: _Optional[bool] = ..., message: _Optional[str] = ..., params: _Optional[_Mapping[str, str]] = ...) -> None: ...

class StatsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StatsReply(_message.Message):
    __slots__ = ("service", "space", "device", "uptime_s", "values")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    SPACE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    service: str
    space: str
    device: str
    uptime_s: float
    values: _containers.ScalarMap[str, float]
    def __init__(self, service: _Optional[str] = ..., space: _Optional[str] = ..., device: _Optional[str] = ..., uptime_s: _Optional[float] = ..., values: _Optional[_Mapping[str, float]] = ...) -> None: ...

class SpaceStatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class MapStatus(_message.Message):
    __slots__ = ("device", "engine", "map_epoch", "keyframes", "metric", "gravity_aligned", "aligned", "via", "sigma_m", "version")
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    ENGINE_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_ALIGNED_FIELD_NUMBER: _ClassVar[int]
    ALIGNED_FIELD_NUMBER: _ClassVar[int]
    VIA_FIELD_NUMBER: _ClassVar[int]
    SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    device: str
    engine: str
    map_epoch: int
    keyframes: int
    metric: bool
    gravity_aligned: bool
    aligned: bool
    via: str
    sigma_m: float
    version: int
    def __init__(self, device: _Optional[str] = ..., engine: _Optional[str] = ..., map_epoch: _Optional[int] = ..., keyframes: _Optional[int] = ..., metric: _Optional[bool] = ..., gravity_aligned: _Optional[bool] = ..., aligned: _Optional[bool] = ..., via: _Optional[str] = ..., sigma_m: _Optional[float] = ..., version: _Optional[int] = ...) -> None: ...

class SpaceStatus(_message.Message):
    __slots__ = ("space", "frame_fixed", "frame_device", "frame_fixed_unix_ms", "keyframes", "landmarks", "constraints", "anchors", "maps", "keyframes_culled", "matches_refused")
    SPACE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIXED_FIELD_NUMBER: _ClassVar[int]
    FRAME_DEVICE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIXED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_FIELD_NUMBER: _ClassVar[int]
    MAPS_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_CULLED_FIELD_NUMBER: _ClassVar[int]
    MATCHES_REFUSED_FIELD_NUMBER: _ClassVar[int]
    space: str
    frame_fixed: bool
    frame_device: str
    frame_fixed_unix_ms: int
    keyframes: int
    landmarks: int
    constraints: int
    anchors: int
    maps: _containers.RepeatedCompositeFieldContainer[MapStatus]
    keyframes_culled: int
    matches_refused: int
    def __init__(self, space: _Optional[str] = ..., frame_fixed: _Optional[bool] = ..., frame_device: _Optional[str] = ..., frame_fixed_unix_ms: _Optional[int] = ..., keyframes: _Optional[int] = ..., landmarks: _Optional[int] = ..., constraints: _Optional[int] = ..., anchors: _Optional[int] = ..., maps: _Optional[_Iterable[_Union[MapStatus, _Mapping]]] = ..., keyframes_culled: _Optional[int] = ..., matches_refused: _Optional[int] = ...) -> None: ...

class ForgetDeviceRequest(_message.Message):
    __slots__ = ("device",)
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    device: str
    def __init__(self, device: _Optional[str] = ...) -> None: ...

class ForgetDeviceReply(_message.Message):
    __slots__ = ("keyframes_removed", "constraints_removed", "maps_unaligned")
    KEYFRAMES_REMOVED_FIELD_NUMBER: _ClassVar[int]
    CONSTRAINTS_REMOVED_FIELD_NUMBER: _ClassVar[int]
    MAPS_UNALIGNED_FIELD_NUMBER: _ClassVar[int]
    keyframes_removed: int
    constraints_removed: int
    maps_unaligned: int
    def __init__(self, keyframes_removed: _Optional[int] = ..., constraints_removed: _Optional[int] = ..., maps_unaligned: _Optional[int] = ...) -> None: ...

class ConstraintsRequest(_message.Message):
    __slots__ = ("after_id",)
    AFTER_ID_FIELD_NUMBER: _ClassVar[int]
    after_id: int
    def __init__(self, after_id: _Optional[int] = ...) -> None: ...

class Constraint(_message.Message):
    __slots__ = ("constraint_id", "kind", "device_a", "engine_a", "map_epoch_a", "frame_seq_a", "device_b", "engine_b", "map_epoch_b", "frame_seq_b", "T_a_b", "inliers", "accepted_unix_ms")
    CONSTRAINT_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    DEVICE_A_FIELD_NUMBER: _ClassVar[int]
    ENGINE_A_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_A_FIELD_NUMBER: _ClassVar[int]
    FRAME_SEQ_A_FIELD_NUMBER: _ClassVar[int]
    DEVICE_B_FIELD_NUMBER: _ClassVar[int]
    ENGINE_B_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_B_FIELD_NUMBER: _ClassVar[int]
    FRAME_SEQ_B_FIELD_NUMBER: _ClassVar[int]
    T_A_B_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    constraint_id: int
    kind: str
    device_a: str
    engine_a: str
    map_epoch_a: int
    frame_seq_a: int
    device_b: str
    engine_b: str
    map_epoch_b: int
    frame_seq_b: int
    T_a_b: _bus_pb2.Pose
    inliers: int
    accepted_unix_ms: int
    def __init__(self, constraint_id: _Optional[int] = ..., kind: _Optional[str] = ..., device_a: _Optional[str] = ..., engine_a: _Optional[str] = ..., map_epoch_a: _Optional[int] = ..., frame_seq_a: _Optional[int] = ..., device_b: _Optional[str] = ..., engine_b: _Optional[str] = ..., map_epoch_b: _Optional[int] = ..., frame_seq_b: _Optional[int] = ..., T_a_b: _Optional[_Union[_bus_pb2.Pose, _Mapping]] = ..., inliers: _Optional[int] = ..., accepted_unix_ms: _Optional[int] = ...) -> None: ...

class ConstraintsReply(_message.Message):
    __slots__ = ("constraints",)
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    constraints: _containers.RepeatedCompositeFieldContainer[Constraint]
    def __init__(self, constraints: _Optional[_Iterable[_Union[Constraint, _Mapping]]] = ...) -> None: ...
