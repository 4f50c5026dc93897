from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ProtocolVersion(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PROTOCOL_VERSION_UNSPECIFIED: _ClassVar[ProtocolVersion]
    PROTOCOL_VERSION_1: _ClassVar[ProtocolVersion]
PROTOCOL_VERSION_UNSPECIFIED: ProtocolVersion
PROTOCOL_VERSION_1: ProtocolVersion

class AgentMessage(_message.Message):
    __slots__ = ("hello", "batch")
    HELLO_FIELD_NUMBER: _ClassVar[int]
    BATCH_FIELD_NUMBER: _ClassVar[int]
    hello: Hello
    batch: FrameBatch
    def __init__(self, hello: _Optional[_Union[Hello, _Mapping]] = ..., batch: _Optional[_Union[FrameBatch, _Mapping]] = ...) -> None: ...

class Hello(_message.Message):
    __slots__ = ("assets", "agent_id", "protocol_version")
    ASSETS_FIELD_NUMBER: _ClassVar[int]
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    assets: _containers.RepeatedScalarFieldContainer[str]
    agent_id: str
    protocol_version: int
    def __init__(self, assets: _Optional[_Iterable[str]] = ..., agent_id: _Optional[str] = ..., protocol_version: _Optional[int] = ...) -> None: ...

class FrameBatch(_message.Message):
    __slots__ = ("frames", "gaps")
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    GAPS_FIELD_NUMBER: _ClassVar[int]
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    gaps: _containers.RepeatedCompositeFieldContainer[Gap]
    def __init__(self, frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., gaps: _Optional[_Iterable[_Union[Gap, _Mapping]]] = ...) -> None: ...

class Gap(_message.Message):
    __slots__ = ("asset", "first_sequence", "last_sequence", "reason")
    class Reason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        REASON_UNSPECIFIED: _ClassVar[Gap.Reason]
        BUFFER_FULL: _ClassVar[Gap.Reason]
        BUFFER_DAMAGED: _ClassVar[Gap.Reason]
        ACQUISITION_OVERRUN: _ClassVar[Gap.Reason]
    REASON_UNSPECIFIED: Gap.Reason
    BUFFER_FULL: Gap.Reason
    BUFFER_DAMAGED: Gap.Reason
    ACQUISITION_OVERRUN: Gap.Reason
    ASSET_FIELD_NUMBER: _ClassVar[int]
    FIRST_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    asset: str
    first_sequence: int
    last_sequence: int
    reason: Gap.Reason
    def __init__(self, asset: _Optional[str] = ..., first_sequence: _Optional[int] = ..., last_sequence: _Optional[int] = ..., reason: _Optional[_Union[Gap.Reason, str]] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("asset", "sequence", "samples_per_rev", "timestamp_unix_nano", "speed_rpm", "samples", "load", "channel")
    ASSET_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_REV_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_UNIX_NANO_FIELD_NUMBER: _ClassVar[int]
    SPEED_RPM_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    LOAD_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    asset: str
    sequence: int
    samples_per_rev: int
    timestamp_unix_nano: int
    speed_rpm: float
    samples: bytes
    load: float
    channel: str
    def __init__(self, asset: _Optional[str] = ..., sequence: _Optional[int] = ..., samples_per_rev: _Optional[int] = ..., timestamp_unix_nano: _Optional[int] = ..., speed_rpm: _Optional[float] = ..., samples: _Optional[bytes] = ..., load: _Optional[float] = ..., channel: _Optional[str] = ...) -> None: ...

class ServerMessage(_message.Message):
    __slots__ = ("welcome", "ack")
    WELCOME_FIELD_NUMBER: _ClassVar[int]
    ACK_FIELD_NUMBER: _ClassVar[int]
    welcome: Welcome
    ack: Ack
    def __init__(self, welcome: _Optional[_Union[Welcome, _Mapping]] = ..., ack: _Optional[_Union[Ack, _Mapping]] = ...) -> None: ...

class AssetPosition(_message.Message):
    __slots__ = ("asset", "has_committed", "committed_sequence")
    ASSET_FIELD_NUMBER: _ClassVar[int]
    HAS_COMMITTED_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    asset: str
    has_committed: bool
    committed_sequence: int
    def __init__(self, asset: _Optional[str] = ..., has_committed: _Optional[bool] = ..., committed_sequence: _Optional[int] = ...) -> None: ...

class Welcome(_message.Message):
    __slots__ = ("positions", "refused_assets", "protocol_version", "max_message_bytes")
    POSITIONS_FIELD_NUMBER: _ClassVar[int]
    REFUSED_ASSETS_FIELD_NUMBER: _ClassVar[int]
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    positions: _containers.RepeatedCompositeFieldContainer[AssetPosition]
    refused_assets: _containers.RepeatedScalarFieldContainer[str]
    protocol_version: int
    max_message_bytes: int
    def __init__(self, positions: _Optional[_Iterable[_Union[AssetPosition, _Mapping]]] = ..., refused_assets: _Optional[_Iterable[str]] = ..., protocol_version: _Optional[int] = ..., max_message_bytes: _Optional[int] = ...) -> None: ...

class Ack(_message.Message):
    __slots__ = ("committed", "rejections")
    COMMITTED_FIELD_NUMBER: _ClassVar[int]
    REJECTIONS_FIELD_NUMBER: _ClassVar[int]
    committed: _containers.RepeatedCompositeFieldContainer[AssetPosition]
    rejections: _containers.RepeatedCompositeFieldContainer[Rejection]
    def __init__(self, committed: _Optional[_Iterable[_Union[AssetPosition, _Mapping]]] = ..., rejections: _Optional[_Iterable[_Union[Rejection, _Mapping]]] = ...) -> None: ...

class Rejection(_message.Message):
    __slots__ = ("asset", "sequence", "reason", "message", "channel")
    class Reason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        REASON_UNSPECIFIED: _ClassVar[Rejection.Reason]
        WRONG_LENGTH: _ClassVar[Rejection.Reason]
        NON_FINITE: _ClassVar[Rejection.Reason]
        BAD_BYTE_COUNT: _ClassVar[Rejection.Reason]
        SEQUENCE_BACKWARDS: _ClassVar[Rejection.Reason]
        UNKNOWN_ASSET: _ClassVar[Rejection.Reason]
        ASSET_NOT_IN_HELLO: _ClassVar[Rejection.Reason]
        BAD_TIMESTAMP: _ClassVar[Rejection.Reason]
        BAD_SPEED: _ClassVar[Rejection.Reason]
        SEQUENCE_OUT_OF_RANGE: _ClassVar[Rejection.Reason]
        BAD_CHANNEL: _ClassVar[Rejection.Reason]
        TOO_MANY_CHANNELS: _ClassVar[Rejection.Reason]
    REASON_UNSPECIFIED: Rejection.Reason
    WRONG_LENGTH: Rejection.Reason
    NON_FINITE: Rejection.Reason
    BAD_BYTE_COUNT: Rejection.Reason
    SEQUENCE_BACKWARDS: Rejection.Reason
    UNKNOWN_ASSET: Rejection.Reason
    ASSET_NOT_IN_HELLO: Rejection.Reason
    BAD_TIMESTAMP: Rejection.Reason
    BAD_SPEED: Rejection.Reason
    SEQUENCE_OUT_OF_RANGE: Rejection.Reason
    BAD_CHANNEL: Rejection.Reason
    TOO_MANY_CHANNELS: Rejection.Reason
    ASSET_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    asset: str
    sequence: int
    reason: Rejection.Reason
    message: str
    channel: str
    def __init__(self, asset: _Optional[str] = ..., sequence: _Optional[int] = ..., reason: _Optional[_Union[Rejection.Reason, str]] = ..., message: _Optional[str] = ..., channel: _Optional[str] = ...) -> None: ...

class RelearnRequest(_message.Message):
    __slots__ = ("asset",)
    ASSET_FIELD_NUMBER: _ClassVar[int]
    asset: str
    def __init__(self, asset: _Optional[str] = ...) -> None: ...

class RelearnResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ImportBaselineRequest(_message.Message):
    __slots__ = ("asset", "baseline")
    ASSET_FIELD_NUMBER: _ClassVar[int]
    BASELINE_FIELD_NUMBER: _ClassVar[int]
    asset: str
    baseline: bytes
    def __init__(self, asset: _Optional[str] = ..., baseline: _Optional[bytes] = ...) -> None: ...

class ImportBaselineResponse(_message.Message):
    __slots__ = ("detectors",)
    DETECTORS_FIELD_NUMBER: _ClassVar[int]
    detectors: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, detectors: _Optional[_Iterable[str]] = ...) -> None: ...

class EvidenceRequest(_message.Message):
    __slots__ = ("asset",)
    ASSET_FIELD_NUMBER: _ClassVar[int]
    asset: str
    def __init__(self, asset: _Optional[str] = ...) -> None: ...

class EvidenceResponse(_message.Message):
    __slots__ = ("records",)
    RECORDS_FIELD_NUMBER: _ClassVar[int]
    records: _containers.RepeatedScalarFieldContainer[bytes]
    def __init__(self, records: _Optional[_Iterable[bytes]] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StatusResponse(_message.Message):
    __slots__ = ("assets",)
    ASSETS_FIELD_NUMBER: _ClassVar[int]
    assets: _containers.RepeatedCompositeFieldContainer[AssetStatus]
    def __init__(self, assets: _Optional[_Iterable[_Union[AssetStatus, _Mapping]]] = ...) -> None: ...

class AssetStatus(_message.Message):
    __slots__ = ("asset", "has_committed", "committed_sequence", "revolutions", "detectors")
    ASSET_FIELD_NUMBER: _ClassVar[int]
    HAS_COMMITTED_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    REVOLUTIONS_FIELD_NUMBER: _ClassVar[int]
    DETECTORS_FIELD_NUMBER: _ClassVar[int]
    asset: str
    has_committed: bool
    committed_sequence: int
    revolutions: int
    detectors: _containers.RepeatedCompositeFieldContainer[DetectorStatus]
    def __init__(self, asset: _Optional[str] = ..., has_committed: _Optional[bool] = ..., committed_sequence: _Optional[int] = ..., revolutions: _Optional[int] = ..., detectors: _Optional[_Iterable[_Union[DetectorStatus, _Mapping]]] = ...) -> None: ...

class DetectorStatus(_message.Message):
    __slots__ = ("name", "phase", "learning_progress", "threshold", "cdd", "channel")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    LEARNING_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    CDD_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    name: str
    phase: str
    learning_progress: float
    threshold: float
    cdd: int
    channel: str
    def __init__(self, name: _Optional[str] = ..., phase: _Optional[str] = ..., learning_progress: _Optional[float] = ..., threshold: _Optional[float] = ..., cdd: _Optional[int] = ..., channel: _Optional[str] = ...) -> None: ...

class UndoRelearnRequest(_message.Message):
    __slots__ = ("asset",)
    ASSET_FIELD_NUMBER: _ClassVar[int]
    asset: str
    def __init__(self, asset: _Optional[str] = ...) -> None: ...

class UndoRelearnResponse(_message.Message):
    __slots__ = ("detectors", "undone_record")
    DETECTORS_FIELD_NUMBER: _ClassVar[int]
    UNDONE_RECORD_FIELD_NUMBER: _ClassVar[int]
    detectors: _containers.RepeatedScalarFieldContainer[str]
    undone_record: int
    def __init__(self, detectors: _Optional[_Iterable[str]] = ..., undone_record: _Optional[int] = ...) -> None: ...

class HistoryRequest(_message.Message):
    __slots__ = ("asset",)
    ASSET_FIELD_NUMBER: _ClassVar[int]
    asset: str
    def __init__(self, asset: _Optional[str] = ...) -> None: ...

class HistoryResponse(_message.Message):
    __slots__ = ("records", "kept_per_asset")
    RECORDS_FIELD_NUMBER: _ClassVar[int]
    KEPT_PER_ASSET_FIELD_NUMBER: _ClassVar[int]
    records: _containers.RepeatedCompositeFieldContainer[AuditRecord]
    kept_per_asset: int
    def __init__(self, records: _Optional[_Iterable[_Union[AuditRecord, _Mapping]]] = ..., kept_per_asset: _Optional[int] = ...) -> None: ...

class AuditRecord(_message.Message):
    __slots__ = ("id", "time_unix_nano", "identity", "action", "outcome", "detail", "detectors", "undoable")
    class Action(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ACTION_UNSPECIFIED: _ClassVar[AuditRecord.Action]
        RELEARN: _ClassVar[AuditRecord.Action]
        IMPORT_BASELINE: _ClassVar[AuditRecord.Action]
        UNDO_RELEARN: _ClassVar[AuditRecord.Action]
        RESET_NUMBERING: _ClassVar[AuditRecord.Action]
    ACTION_UNSPECIFIED: AuditRecord.Action
    RELEARN: AuditRecord.Action
    IMPORT_BASELINE: AuditRecord.Action
    UNDO_RELEARN: AuditRecord.Action
    RESET_NUMBERING: AuditRecord.Action
    class Outcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        OUTCOME_UNSPECIFIED: _ClassVar[AuditRecord.Outcome]
        DONE: _ClassVar[AuditRecord.Outcome]
        FAILED: _ClassVar[AuditRecord.Outcome]
        UNCONFIRMED: _ClassVar[AuditRecord.Outcome]
    OUTCOME_UNSPECIFIED: AuditRecord.Outcome
    DONE: AuditRecord.Outcome
    FAILED: AuditRecord.Outcome
    UNCONFIRMED: AuditRecord.Outcome
    ID_FIELD_NUMBER: _ClassVar[int]
    TIME_UNIX_NANO_FIELD_NUMBER: _ClassVar[int]
    IDENTITY_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    DETECTORS_FIELD_NUMBER: _ClassVar[int]
    UNDOABLE_FIELD_NUMBER: _ClassVar[int]
    id: int
    time_unix_nano: int
    identity: str
    action: AuditRecord.Action
    outcome: AuditRecord.Outcome
    detail: str
    detectors: _containers.RepeatedCompositeFieldContainer[AuditDetector]
    undoable: bool
    def __init__(self, id: _Optional[int] = ..., time_unix_nano: _Optional[int] = ..., identity: _Optional[str] = ..., action: _Optional[_Union[AuditRecord.Action, str]] = ..., outcome: _Optional[_Union[AuditRecord.Outcome, str]] = ..., detail: _Optional[str] = ..., detectors: _Optional[_Iterable[_Union[AuditDetector, _Mapping]]] = ..., undoable: _Optional[bool] = ...) -> None: ...

class AuditDetector(_message.Message):
    __slots__ = ("name", "phase_before", "threshold_before", "cdd_before", "threshold_after", "phase_after")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PHASE_BEFORE_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_BEFORE_FIELD_NUMBER: _ClassVar[int]
    CDD_BEFORE_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_AFTER_FIELD_NUMBER: _ClassVar[int]
    PHASE_AFTER_FIELD_NUMBER: _ClassVar[int]
    name: str
    phase_before: str
    threshold_before: float
    cdd_before: int
    threshold_after: float
    phase_after: str
    def __init__(self, name: _Optional[str] = ..., phase_before: _Optional[str] = ..., threshold_before: _Optional[float] = ..., cdd_before: _Optional[int] = ..., threshold_after: _Optional[float] = ..., phase_after: _Optional[str] = ...) -> None: ...

class ResetNumberingRequest(_message.Message):
    __slots__ = ("asset",)
    ASSET_FIELD_NUMBER: _ClassVar[int]
    asset: str
    def __init__(self, asset: _Optional[str] = ...) -> None: ...

class ResetNumberingResponse(_message.Message):
    __slots__ = ("had_committed", "previous_sequence")
    HAD_COMMITTED_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    had_committed: bool
    previous_sequence: int
    def __init__(self, had_committed: _Optional[bool] = ..., previous_sequence: _Optional[int] = ...) -> None: ...
