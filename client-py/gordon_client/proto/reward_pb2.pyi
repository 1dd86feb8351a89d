from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Object(_message.Message):
    __slots__ = ("id", "robot", "center", "half_extents", "orientation")
    ID_FIELD_NUMBER: _ClassVar[int]
    CLASS_FIELD_NUMBER: _ClassVar[int]
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    HALF_EXTENTS_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    id: str
    robot: bool
    center: _containers.RepeatedScalarFieldContainer[float]
    half_extents: _containers.RepeatedScalarFieldContainer[float]
    orientation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, id: _Optional[str] = ..., robot: _Optional[bool] = ..., center: _Optional[_Iterable[float]] = ..., half_extents: _Optional[_Iterable[float]] = ..., orientation: _Optional[_Iterable[float]] = ..., **kwargs) -> None: ...

class Frame(_message.Message):
    __slots__ = ("episode_id", "step", "reset", "subtask", "objects", "end")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    reset: bool
    subtask: int
    objects: _containers.RepeatedCompositeFieldContainer[Object]
    end: bool
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ..., reset: _Optional[bool] = ..., subtask: _Optional[int] = ..., objects: _Optional[_Iterable[_Union[Object, _Mapping]]] = ..., end: _Optional[bool] = ...) -> None: ...

class ScoreRequest(_message.Message):
    __slots__ = ("task", "sequence", "frames")
    TASK_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    task: str
    sequence: int
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    def __init__(self, task: _Optional[str] = ..., sequence: _Optional[int] = ..., frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("field", "reason")
    FIELD_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    field: str
    reason: str
    def __init__(self, field: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("reward", "distance", "goal_prob", "goal", "subtask", "subtask_done", "task_done", "version", "model_hash", "error", "goal_streak")
    REWARD_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    GOAL_PROB_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_DONE_FIELD_NUMBER: _ClassVar[int]
    TASK_DONE_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_HASH_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    GOAL_STREAK_FIELD_NUMBER: _ClassVar[int]
    reward: float
    distance: float
    goal_prob: float
    goal: bool
    subtask: int
    subtask_done: bool
    task_done: bool
    version: str
    model_hash: str
    error: FrameError
    goal_streak: int
    def __init__(self, reward: _Optional[float] = ..., distance: _Optional[float] = ..., goal_prob: _Optional[float] = ..., goal: _Optional[bool] = ..., subtask: _Optional[int] = ..., subtask_done: _Optional[bool] = ..., task_done: _Optional[bool] = ..., version: _Optional[str] = ..., model_hash: _Optional[str] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ..., goal_streak: _Optional[int] = ...) -> None: ...

class ScoreResponse(_message.Message):
    __slots__ = ("sequence", "results")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    results: _containers.RepeatedCompositeFieldContainer[FrameResult]
    def __init__(self, sequence: _Optional[int] = ..., results: _Optional[_Iterable[_Union[FrameResult, _Mapping]]] = ...) -> None: ...

class DescribeTaskRequest(_message.Message):
    __slots__ = ("task",)
    TASK_FIELD_NUMBER: _ClassVar[int]
    task: str
    def __init__(self, task: _Optional[str] = ...) -> None: ...

class Subtask(_message.Message):
    __slots__ = ("index", "name", "goal_threshold")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    GOAL_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    index: int
    name: str
    goal_threshold: float
    def __init__(self, index: _Optional[int] = ..., name: _Optional[str] = ..., goal_threshold: _Optional[float] = ...) -> None: ...

class DescribeTaskResponse(_message.Message):
    __slots__ = ("task", "box_dim", "classes", "version", "model_hash", "subtasks", "max_objects", "beta", "goal_threshold", "distance_scale", "tasks")
    TASK_FIELD_NUMBER: _ClassVar[int]
    BOX_DIM_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_HASH_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    MAX_OBJECTS_FIELD_NUMBER: _ClassVar[int]
    BETA_FIELD_NUMBER: _ClassVar[int]
    GOAL_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_SCALE_FIELD_NUMBER: _ClassVar[int]
    TASKS_FIELD_NUMBER: _ClassVar[int]
    task: str
    box_dim: int
    classes: _containers.RepeatedScalarFieldContainer[str]
    version: str
    model_hash: str
    subtasks: _containers.RepeatedCompositeFieldContainer[Subtask]
    max_objects: int
    beta: float
    goal_threshold: float
    distance_scale: float
    tasks: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, task: _Optional[str] = ..., box_dim: _Optional[int] = ..., classes: _Optional[_Iterable[str]] = ..., version: _Optional[str] = ..., model_hash: _Optional[str] = ..., subtasks: _Optional[_Iterable[_Union[Subtask, _Mapping]]] = ..., max_objects: _Optional[int] = ..., beta: _Optional[float] = ..., goal_threshold: _Optional[float] = ..., distance_scale: _Optional[float] = ..., tasks: _Optional[_Iterable[str]] = ...) -> None: ...

class EndEpisodesRequest(_message.Message):
    __slots__ = ("task", "episode_ids")
    TASK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDS_FIELD_NUMBER: _ClassVar[int]
    task: str
    episode_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, task: _Optional[str] = ..., episode_ids: _Optional[_Iterable[str]] = ...) -> None: ...

class EndEpisodesResponse(_message.Message):
    __slots__ = ("ended",)
    ENDED_FIELD_NUMBER: _ClassVar[int]
    ended: int
    def __init__(self, ended: _Optional[int] = ...) -> None: ...

class EpisodeResume(_message.Message):
    __slots__ = ("episode_id", "version", "model_hash", "frames", "subtask", "goal_streak", "task_done")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_HASH_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_FIELD_NUMBER: _ClassVar[int]
    GOAL_STREAK_FIELD_NUMBER: _ClassVar[int]
    TASK_DONE_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    version: str
    model_hash: str
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    subtask: int
    goal_streak: int
    task_done: bool
    def __init__(self, episode_id: _Optional[str] = ..., version: _Optional[str] = ..., model_hash: _Optional[str] = ..., frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., subtask: _Optional[int] = ..., goal_streak: _Optional[int] = ..., task_done: _Optional[bool] = ...) -> None: ...

class ResumeEpisodesRequest(_message.Message):
    __slots__ = ("task", "episodes")
    TASK_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    task: str
    episodes: _containers.RepeatedCompositeFieldContainer[EpisodeResume]
    def __init__(self, task: _Optional[str] = ..., episodes: _Optional[_Iterable[_Union[EpisodeResume, _Mapping]]] = ...) -> None: ...

class ResumeEpisodesResponse(_message.Message):
    __slots__ = ("errors",)
    ERRORS_FIELD_NUMBER: _ClassVar[int]
    errors: _containers.RepeatedCompositeFieldContainer[FrameError]
    def __init__(self, errors: _Optional[_Iterable[_Union[FrameError, _Mapping]]] = ...) -> None: ...
