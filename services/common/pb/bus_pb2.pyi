from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Codec(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CODEC_UNSPECIFIED: _ClassVar[Codec]
    CODEC_H264: _ClassVar[Codec]

class TrackingState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRACKING_STATE_UNSPECIFIED: _ClassVar[TrackingState]
    TRACKING_STATE_INITIALIZING: _ClassVar[TrackingState]
    TRACKING_STATE_TRACKING: _ClassVar[TrackingState]
    TRACKING_STATE_LOST: _ClassVar[TrackingState]
    TRACKING_STATE_RELOCALIZED: _ClassVar[TrackingState]

class AnchorOp(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ANCHOR_OP_UNSPECIFIED: _ClassVar[AnchorOp]
    ANCHOR_OP_HOST: _ClassVar[AnchorOp]
    ANCHOR_OP_RESOLVE: _ClassVar[AnchorOp]
    ANCHOR_OP_UPDATE: _ClassVar[AnchorOp]
    ANCHOR_OP_DELETE: _ClassVar[AnchorOp]
    ANCHOR_OP_LIST: _ClassVar[AnchorOp]

class AnchorStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ANCHOR_STATUS_OK: _ClassVar[AnchorStatus]
    ANCHOR_STATUS_NOT_FOUND: _ClassVar[AnchorStatus]
    ANCHOR_STATUS_CONFLICT: _ClassVar[AnchorStatus]
    ANCHOR_STATUS_INVALID: _ClassVar[AnchorStatus]
    ANCHOR_STATUS_QUOTA: _ClassVar[AnchorStatus]
    ANCHOR_STATUS_NOT_PLACED: _ClassVar[AnchorStatus]
CODEC_UNSPECIFIED: Codec
CODEC_H264: Codec
TRACKING_STATE_UNSPECIFIED: TrackingState
TRACKING_STATE_INITIALIZING: TrackingState
TRACKING_STATE_TRACKING: TrackingState
TRACKING_STATE_LOST: TrackingState
TRACKING_STATE_RELOCALIZED: TrackingState
ANCHOR_OP_UNSPECIFIED: AnchorOp
ANCHOR_OP_HOST: AnchorOp
ANCHOR_OP_RESOLVE: AnchorOp
ANCHOR_OP_UPDATE: AnchorOp
ANCHOR_OP_DELETE: AnchorOp
ANCHOR_OP_LIST: AnchorOp
ANCHOR_STATUS_OK: AnchorStatus
ANCHOR_STATUS_NOT_FOUND: AnchorStatus
ANCHOR_STATUS_CONFLICT: AnchorStatus
ANCHOR_STATUS_INVALID: AnchorStatus
ANCHOR_STATUS_QUOTA: AnchorStatus
ANCHOR_STATUS_NOT_PLACED: AnchorStatus

class Hop(_message.Message):
    __slots__ = ("service", "event", "stamp_ns", "host")
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    EVENT_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    HOST_FIELD_NUMBER: _ClassVar[int]
    service: str
    event: str
    stamp_ns: int
    host: str
    def __init__(self, service: _Optional[str] = ..., event: _Optional[str] = ..., stamp_ns: _Optional[int] = ..., host: _Optional[str] = ...) -> None: ...

class Header(_message.Message):
    __slots__ = ("space", "device", "frame_seq", "capture_stamp_ns", "capture_server_ns", "trace")
    SPACE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    FRAME_SEQ_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_SERVER_NS_FIELD_NUMBER: _ClassVar[int]
    TRACE_FIELD_NUMBER: _ClassVar[int]
    space: str
    device: str
    frame_seq: int
    capture_stamp_ns: int
    capture_server_ns: int
    trace: _containers.RepeatedCompositeFieldContainer[Hop]
    def __init__(self, space: _Optional[str] = ..., device: _Optional[str] = ..., frame_seq: _Optional[int] = ..., capture_stamp_ns: _Optional[int] = ..., capture_server_ns: _Optional[int] = ..., trace: _Optional[_Iterable[_Union[Hop, _Mapping]]] = ...) -> None: ...

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("position_m", "qw", "qx", "qy", "qz")
    POSITION_M_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    position_m: Vec3
    qw: float
    qx: float
    qy: float
    qz: float
    def __init__(self, position_m: _Optional[_Union[Vec3, _Mapping]] = ..., qw: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ...) -> None: ...

class ImuSample(_message.Message):
    __slots__ = ("stamp_ns", "gyro_rad_s", "accel_m_s2")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    GYRO_RAD_S_FIELD_NUMBER: _ClassVar[int]
    ACCEL_M_S2_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    gyro_rad_s: Vec3
    accel_m_s2: Vec3
    def __init__(self, stamp_ns: _Optional[int] = ..., gyro_rad_s: _Optional[_Union[Vec3, _Mapping]] = ..., accel_m_s2: _Optional[_Union[Vec3, _Mapping]] = ...) -> None: ...

class ImuBatch(_message.Message):
    __slots__ = ("header", "samples")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    header: Header
    samples: _containers.RepeatedCompositeFieldContainer[ImuSample]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., samples: _Optional[_Iterable[_Union[ImuSample, _Mapping]]] = ...) -> None: ...

class VideoPacket(_message.Message):
    __slots__ = ("header", "codec", "access_unit", "keyframe", "width", "height")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CODEC_FIELD_NUMBER: _ClassVar[int]
    ACCESS_UNIT_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    header: Header
    codec: Codec
    access_unit: bytes
    keyframe: bool
    width: int
    height: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., codec: _Optional[_Union[Codec, str]] = ..., access_unit: _Optional[bytes] = ..., keyframe: _Optional[bool] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("header", "width", "height", "gray8", "blur_laplacian_var", "imu", "keyframe")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    GRAY8_FIELD_NUMBER: _ClassVar[int]
    BLUR_LAPLACIAN_VAR_FIELD_NUMBER: _ClassVar[int]
    IMU_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    header: Header
    width: int
    height: int
    gray8: bytes
    blur_laplacian_var: float
    imu: _containers.RepeatedCompositeFieldContainer[ImuSample]
    keyframe: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., gray8: _Optional[bytes] = ..., blur_laplacian_var: _Optional[float] = ..., imu: _Optional[_Iterable[_Union[ImuSample, _Mapping]]] = ..., keyframe: _Optional[bool] = ...) -> None: ...

class FrameMeta(_message.Message):
    __slots__ = ("header", "width", "height", "blur_laplacian_var", "imu", "keyframe")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    BLUR_LAPLACIAN_VAR_FIELD_NUMBER: _ClassVar[int]
    IMU_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    header: Header
    width: int
    height: int
    blur_laplacian_var: float
    imu: _containers.RepeatedCompositeFieldContainer[ImuSample]
    keyframe: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., blur_laplacian_var: _Optional[float] = ..., imu: _Optional[_Iterable[_Union[ImuSample, _Mapping]]] = ..., keyframe: _Optional[bool] = ...) -> None: ...

class EngineHealth(_message.Message):
    __slots__ = ("tracked_features", "inliers", "residual_px", "keyframes")
    TRACKED_FEATURES_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_PX_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    tracked_features: int
    inliers: int
    residual_px: float
    keyframes: int
    def __init__(self, tracked_features: _Optional[int] = ..., inliers: _Optional[int] = ..., residual_px: _Optional[float] = ..., keyframes: _Optional[int] = ...) -> None: ...

class EnginePose(_message.Message):
    __slots__ = ("header", "engine", "map_epoch", "state", "pose_valid", "T_local_body", "metric", "health", "processing_ms", "frames_dropped", "gravity_aligned", "epoch_link")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ENGINE_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    POSE_VALID_FIELD_NUMBER: _ClassVar[int]
    T_LOCAL_BODY_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    HEALTH_FIELD_NUMBER: _ClassVar[int]
    PROCESSING_MS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_ALIGNED_FIELD_NUMBER: _ClassVar[int]
    EPOCH_LINK_FIELD_NUMBER: _ClassVar[int]
    header: Header
    engine: str
    map_epoch: int
    state: TrackingState
    pose_valid: bool
    T_local_body: Pose
    metric: bool
    health: EngineHealth
    processing_ms: float
    frames_dropped: int
    gravity_aligned: bool
    epoch_link: EpochLink
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., engine: _Optional[str] = ..., map_epoch: _Optional[int] = ..., state: _Optional[_Union[TrackingState, str]] = ..., pose_valid: _Optional[bool] = ..., T_local_body: _Optional[_Union[Pose, _Mapping]] = ..., metric: _Optional[bool] = ..., health: _Optional[_Union[EngineHealth, _Mapping]] = ..., processing_ms: _Optional[float] = ..., frames_dropped: _Optional[int] = ..., gravity_aligned: _Optional[bool] = ..., epoch_link: _Optional[_Union[EpochLink, _Mapping]] = ...) -> None: ...

class EpochLink(_message.Message):
    __slots__ = ("previous_epoch", "T_previous_current", "sigma_m", "sigma_deg")
    PREVIOUS_EPOCH_FIELD_NUMBER: _ClassVar[int]
    T_PREVIOUS_CURRENT_FIELD_NUMBER: _ClassVar[int]
    SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    SIGMA_DEG_FIELD_NUMBER: _ClassVar[int]
    previous_epoch: int
    T_previous_current: Pose
    sigma_m: float
    sigma_deg: float
    def __init__(self, previous_epoch: _Optional[int] = ..., T_previous_current: _Optional[_Union[Pose, _Mapping]] = ..., sigma_m: _Optional[float] = ..., sigma_deg: _Optional[float] = ...) -> None: ...

class SelectedPose(_message.Message):
    __slots__ = ("header", "source", "pose_valid", "T_local_cam", "global_valid", "T_global_cam", "predicted_error_m", "metric", "alignment_version", "global_error_m")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    POSE_VALID_FIELD_NUMBER: _ClassVar[int]
    T_LOCAL_CAM_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_VALID_FIELD_NUMBER: _ClassVar[int]
    T_GLOBAL_CAM_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    ALIGNMENT_VERSION_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    header: Header
    source: str
    pose_valid: bool
    T_local_cam: Pose
    global_valid: bool
    T_global_cam: Pose
    predicted_error_m: float
    metric: bool
    alignment_version: int
    global_error_m: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., source: _Optional[str] = ..., pose_valid: _Optional[bool] = ..., T_local_cam: _Optional[_Union[Pose, _Mapping]] = ..., global_valid: _Optional[bool] = ..., T_global_cam: _Optional[_Union[Pose, _Mapping]] = ..., predicted_error_m: _Optional[float] = ..., metric: _Optional[bool] = ..., alignment_version: _Optional[int] = ..., global_error_m: _Optional[float] = ...) -> None: ...

class Keypoint(_message.Message):
    __slots__ = ("x_px", "y_px", "octave", "angle_deg", "landmark_id")
    X_PX_FIELD_NUMBER: _ClassVar[int]
    Y_PX_FIELD_NUMBER: _ClassVar[int]
    OCTAVE_FIELD_NUMBER: _ClassVar[int]
    ANGLE_DEG_FIELD_NUMBER: _ClassVar[int]
    LANDMARK_ID_FIELD_NUMBER: _ClassVar[int]
    x_px: float
    y_px: float
    octave: int
    angle_deg: float
    landmark_id: int
    def __init__(self, x_px: _Optional[float] = ..., y_px: _Optional[float] = ..., octave: _Optional[int] = ..., angle_deg: _Optional[float] = ..., landmark_id: _Optional[int] = ...) -> None: ...

class Landmark(_message.Message):
    __slots__ = ("id", "position_local_m")
    ID_FIELD_NUMBER: _ClassVar[int]
    POSITION_LOCAL_M_FIELD_NUMBER: _ClassVar[int]
    id: int
    position_local_m: Vec3
    def __init__(self, id: _Optional[int] = ..., position_local_m: _Optional[_Union[Vec3, _Mapping]] = ...) -> None: ...

class Keyframe(_message.Message):
    __slots__ = ("header", "engine", "map_epoch", "keyframe_id", "T_local_cam", "keypoints", "descriptors", "descriptor_bytes", "landmarks", "fx_px", "fy_px", "cx_px", "cy_px", "T_body_cam", "metric", "gravity_aligned", "keypoint_scale_factor")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ENGINE_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_ID_FIELD_NUMBER: _ClassVar[int]
    T_LOCAL_CAM_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_BYTES_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    FX_PX_FIELD_NUMBER: _ClassVar[int]
    FY_PX_FIELD_NUMBER: _ClassVar[int]
    CX_PX_FIELD_NUMBER: _ClassVar[int]
    CY_PX_FIELD_NUMBER: _ClassVar[int]
    T_BODY_CAM_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_ALIGNED_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_SCALE_FACTOR_FIELD_NUMBER: _ClassVar[int]
    header: Header
    engine: str
    map_epoch: int
    keyframe_id: int
    T_local_cam: Pose
    keypoints: _containers.RepeatedCompositeFieldContainer[Keypoint]
    descriptors: bytes
    descriptor_bytes: int
    landmarks: _containers.RepeatedCompositeFieldContainer[Landmark]
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_body_cam: Pose
    metric: bool
    gravity_aligned: bool
    keypoint_scale_factor: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., engine: _Optional[str] = ..., map_epoch: _Optional[int] = ..., keyframe_id: _Optional[int] = ..., T_local_cam: _Optional[_Union[Pose, _Mapping]] = ..., keypoints: _Optional[_Iterable[_Union[Keypoint, _Mapping]]] = ..., descriptors: _Optional[bytes] = ..., descriptor_bytes: _Optional[int] = ..., landmarks: _Optional[_Iterable[_Union[Landmark, _Mapping]]] = ..., fx_px: _Optional[float] = ..., fy_px: _Optional[float] = ..., cx_px: _Optional[float] = ..., cy_px: _Optional[float] = ..., T_body_cam: _Optional[_Union[Pose, _Mapping]] = ..., metric: _Optional[bool] = ..., gravity_aligned: _Optional[bool] = ..., keypoint_scale_factor: _Optional[float] = ...) -> None: ...

class Alignment(_message.Message):
    __slots__ = ("space", "device", "engine", "map_epoch", "T_global_local", "scale", "residual_m", "version", "stamp_ns", "valid", "sigma_m", "sigma_deg", "constraints", "keyframe_id", "via")
    SPACE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    ENGINE_FIELD_NUMBER: _ClassVar[int]
    MAP_EPOCH_FIELD_NUMBER: _ClassVar[int]
    T_GLOBAL_LOCAL_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_M_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    SIGMA_DEG_FIELD_NUMBER: _ClassVar[int]
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_ID_FIELD_NUMBER: _ClassVar[int]
    VIA_FIELD_NUMBER: _ClassVar[int]
    space: str
    device: str
    engine: str
    map_epoch: int
    T_global_local: Pose
    scale: float
    residual_m: float
    version: int
    stamp_ns: int
    valid: bool
    sigma_m: float
    sigma_deg: float
    constraints: int
    keyframe_id: int
    via: str
    def __init__(self, space: _Optional[str] = ..., device: _Optional[str] = ..., engine: _Optional[str] = ..., map_epoch: _Optional[int] = ..., T_global_local: _Optional[_Union[Pose, _Mapping]] = ..., scale: _Optional[float] = ..., residual_m: _Optional[float] = ..., version: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., valid: _Optional[bool] = ..., sigma_m: _Optional[float] = ..., sigma_deg: _Optional[float] = ..., constraints: _Optional[int] = ..., keyframe_id: _Optional[int] = ..., via: _Optional[str] = ...) -> None: ...

class Anchor(_message.Message):
    __slots__ = ("space", "anchor_id", "T_global_anchor", "created_by", "created_stamp_ns", "attributes", "payload", "expires_unix_ms", "etag", "version", "updated_unix_ms")
    class AttributesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    SPACE_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_ID_FIELD_NUMBER: _ClassVar[int]
    T_GLOBAL_ANCHOR_FIELD_NUMBER: _ClassVar[int]
    CREATED_BY_FIELD_NUMBER: _ClassVar[int]
    CREATED_STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    ATTRIBUTES_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    ETAG_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    UPDATED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    space: str
    anchor_id: str
    T_global_anchor: Pose
    created_by: str
    created_stamp_ns: int
    attributes: _containers.ScalarMap[str, str]
    payload: bytes
    expires_unix_ms: int
    etag: str
    version: int
    updated_unix_ms: int
    def __init__(self, space: _Optional[str] = ..., anchor_id: _Optional[str] = ..., T_global_anchor: _Optional[_Union[Pose, _Mapping]] = ..., created_by: _Optional[str] = ..., created_stamp_ns: _Optional[int] = ..., attributes: _Optional[_Mapping[str, str]] = ..., payload: _Optional[bytes] = ..., expires_unix_ms: _Optional[int] = ..., etag: _Optional[str] = ..., version: _Optional[int] = ..., updated_unix_ms: _Optional[int] = ...) -> None: ...

class AnchorRequest(_message.Message):
    __slots__ = ("op", "space", "device", "anchor_id", "frame_seq", "T_cam_anchor", "T_global_anchor", "payload", "ttl_s", "if_match", "attributes", "replace_attributes")
    class AttributesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    OP_FIELD_NUMBER: _ClassVar[int]
    SPACE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_SEQ_FIELD_NUMBER: _ClassVar[int]
    T_CAM_ANCHOR_FIELD_NUMBER: _ClassVar[int]
    T_GLOBAL_ANCHOR_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    IF_MATCH_FIELD_NUMBER: _ClassVar[int]
    ATTRIBUTES_FIELD_NUMBER: _ClassVar[int]
    REPLACE_ATTRIBUTES_FIELD_NUMBER: _ClassVar[int]
    op: AnchorOp
    space: str
    device: str
    anchor_id: str
    frame_seq: int
    T_cam_anchor: Pose
    T_global_anchor: Pose
    payload: bytes
    ttl_s: float
    if_match: str
    attributes: _containers.ScalarMap[str, str]
    replace_attributes: bool
    def __init__(self, op: _Optional[_Union[AnchorOp, str]] = ..., space: _Optional[str] = ..., device: _Optional[str] = ..., anchor_id: _Optional[str] = ..., frame_seq: _Optional[int] = ..., T_cam_anchor: _Optional[_Union[Pose, _Mapping]] = ..., T_global_anchor: _Optional[_Union[Pose, _Mapping]] = ..., payload: _Optional[bytes] = ..., ttl_s: _Optional[float] = ..., if_match: _Optional[str] = ..., attributes: _Optional[_Mapping[str, str]] = ..., replace_attributes: _Optional[bool] = ...) -> None: ...

class AnchorReply(_message.Message):
    __slots__ = ("status", "message", "anchors")
    STATUS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_FIELD_NUMBER: _ClassVar[int]
    status: AnchorStatus
    message: str
    anchors: _containers.RepeatedCompositeFieldContainer[Anchor]
    def __init__(self, status: _Optional[_Union[AnchorStatus, str]] = ..., message: _Optional[str] = ..., anchors: _Optional[_Iterable[_Union[Anchor, _Mapping]]] = ...) -> None: ...

class KeyframeRequest(_message.Message):
    __slots__ = ("header", "reason")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    header: Header
    reason: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., reason: _Optional[str] = ...) -> None: ...

class Admission(_message.Message):
    __slots__ = ("space", "device", "session_id", "expires_at")
    SPACE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_AT_FIELD_NUMBER: _ClassVar[int]
    space: str
    device: str
    session_id: int
    expires_at: int
    def __init__(self, space: _Optional[str] = ..., device: _Optional[str] = ..., session_id: _Optional[int] = ..., expires_at: _Optional[int] = ...) -> None: ...
