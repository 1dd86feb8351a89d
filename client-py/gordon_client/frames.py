"""Wire frames for a batch of scenes built from numpy arrays, without one protobuf object
per box.

A vector env's scenes share one layout (the same objects, in the same order, every step):
only the boxes' numbers and the frame header change. ``FrameEncoder`` writes the
layout's bytes once and, per batch, copies them and drops the boxes' float32 bytes into
place (one numpy scatter for the whole batch), then adds each frame's header. The bytes
are exactly what ``frame_to_proto(...).SerializeToString()`` gives for the same frame
(tests/test_frames.py), so the server cannot tell the two paths apart.

Why: building ``pb.Object``s one by one costs ~3 µs a box in Python, ~45 µs for a
15-object frame, which at 150 env steps/s is 7 ms of every second of one core.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .proto import reward_pb2 as pb
from .scene import SceneLayout

# Field tags (field number << 3 | wire type) of gordon.v1.Object and gordon.v1.Frame.
_OBJ_ID, _OBJ_CLASS, _OBJ_ROBOT = 0x0A, 0x12, 0x18
_OBJ_CENTER, _OBJ_HALF, _OBJ_ORIENTATION = 0x22, 0x2A, 0x32
_FRAME_EPISODE, _FRAME_STEP, _FRAME_RESET, _FRAME_SUBTASK = 0x0A, 0x10, 0x18, 0x20
_FRAME_OBJECT, _FRAME_END = 0x2A, 0x30
_TRUE_RESET, _TRUE_END = bytes([_FRAME_RESET, 1]), bytes([_FRAME_END, 1])
_EPISODE_TAG, _STEP_TAG, _SUBTASK_TAG = bytes([_FRAME_EPISODE]), bytes([_FRAME_STEP]), bytes([_FRAME_SUBTASK])
#: gordon.v1.ScoreRequest.frames
_FRAMES_FIELD = bytes([0x1A])


def _varint(n: int) -> bytes:
    if n < 0x80:
        return _SMALL[n]
    if n < 0x4000:  # frame lengths and most steps: two bytes
        return bytes((n & 0x7F | 0x80, n >> 7))
    out = bytearray()
    while True:
        low = n & 0x7F
        n >>= 7
        if n:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


_SMALL = [bytes([i]) for i in range(0x80)]


def _string(tag: int, s: str) -> bytes:
    raw = s.encode()
    return bytes([tag]) + _varint(len(raw)) + raw if raw else b""


@dataclass(frozen=True, slots=True)
class EncodedFrames:
    """Serialised frames as a ``ScoreRequest``'s ``frames`` field (``payload``), with what
    the client's resume log needs of each: its episode, reset and end flags, and where its
    bytes are (parsed only if the episode has to be resumed)."""

    payload: bytes
    episodes: tuple[str, ...]
    resets: tuple[bool, ...]
    ends: tuple[bool, ...]
    #: Each frame's bytes: ``payload[start:stop]``.
    spans: tuple[tuple[int, int], ...]

    @property
    def count(self) -> int:
        return len(self.episodes)

    def subset(self, idx: Sequence[int]) -> EncodedFrames:
        """Frames ``idx`` (in that order) as a batch of their own."""
        parts: list[bytes] = []
        spans = []
        at = 0
        for k in idx:
            start, stop = self.spans[k]
            tag = _FRAMES_FIELD + _varint(stop - start)
            parts += (tag, self.payload[start:stop])
            at += len(tag)
            spans.append((at, at + stop - start))
            at += stop - start
        pick = lambda xs: tuple(xs[k] for k in idx)  # noqa: E731
        return EncodedFrames(b"".join(parts), pick(self.episodes), pick(self.resets), pick(self.ends), tuple(spans))

    def message(self, k: int) -> pb.Frame:
        start, stop = self.spans[k]
        return pb.Frame.FromString(self.payload[start:stop])


class FrameEncoder:
    """Serialised ``gordon.v1.Frame``s for batches of scenes in one ``SceneLayout``.

    >>> enc = FrameEncoder(layout)
    >>> frames = enc.frames(episodes, steps, centers, half_extents, resets=resets)
    >>> client.score(task, frames)
    """

    def __init__(self, layout: SceneLayout) -> None:
        self.layout = layout
        d = layout.dim
        floats = bytes(4)  # placeholders, overwritten per frame
        block = bytearray()
        slots: list[int] = []  # byte offset of each float, in (center, half, quat) object order
        for oid, cls, robot, oriented in zip(layout.ids, layout.classes, layout.robot, layout.oriented, strict=True):
            body = bytearray(_string(_OBJ_ID, oid) + _string(_OBJ_CLASS, cls))
            if robot:
                body += bytes([_OBJ_ROBOT, 1])
            offsets: list[int] = []
            for tag, n in ((_OBJ_CENTER, d), (_OBJ_HALF, d), (_OBJ_ORIENTATION, 4 if oriented else 0)):
                if n == 0:
                    continue
                body += bytes([tag]) + _varint(4 * n)
                offsets.extend(len(body) + 4 * j for j in range(n))
                body += floats * n
            head = bytes([_FRAME_OBJECT]) + _varint(len(body))
            base = len(block) + len(head)
            slots.extend(base + o for o in offsets)
            block += head + body
        self._block = np.frombuffer(bytes(block), dtype=np.uint8)
        # Byte positions of every float's 4 bytes, flattened in float order.
        self._bytes_at = (np.asarray(slots, dtype=np.int64)[:, None] + np.arange(4)).ravel()
        # With oriented objects: the columns of [centre, half extents, quaternion] per
        # object that the block holds (quaternions of oriented objects only).
        has_quat = np.asarray(layout.oriented, dtype=bool)
        keep = np.ones((len(has_quat), 2 * d + 4), dtype=bool)
        keep[:, 2 * d :] = has_quat[:, None]
        self._keep = np.flatnonzero(keep.ravel()) if has_quat.any() else None
        self._episode_fields: dict[str, bytes] = {}

    def _episode_field(self, episode: str) -> bytes:
        """``episode_id``'s bytes, kept for the episode's next frames (a vector env sends
        one episode's frames step after step)."""
        head = self._episode_fields.get(episode)
        if head is None:
            if len(self._episode_fields) >= 4096:
                self._episode_fields.clear()
            head = self._episode_fields[episode] = _string(_FRAME_EPISODE, episode)
        return head

    def _floats(self, centers: np.ndarray, halves: np.ndarray, quats: np.ndarray | None) -> np.ndarray:
        """``[N, F]`` float32 values in the block's float order."""
        n, m, d = len(centers), len(self.layout.ids), self.layout.dim
        parts = [np.asarray(centers, dtype=np.float32).reshape(n, m, d), np.asarray(halves, dtype=np.float32).reshape(n, m, d)]
        if self._keep is None:
            return np.concatenate(parts, axis=2).reshape(n, -1)
        if quats is None:
            raise ValueError("orientations: this layout has oriented objects")
        parts.append(np.asarray(quats, dtype=np.float32).reshape(n, m, 4))
        return np.concatenate(parts, axis=2).reshape(n, -1)[:, self._keep]

    def _rows(self, centers: np.ndarray, half_extents: np.ndarray, orientations: np.ndarray | None) -> memoryview:
        """Every frame's objects block, back to back (one numpy scatter for the batch)."""
        values = self._floats(centers, half_extents, orientations)
        blocks = np.empty((len(values), self._block.size), dtype=np.uint8)
        blocks[:] = self._block
        blocks[:, self._bytes_at] = np.ascontiguousarray(values).view(np.uint8).reshape(len(values), -1)
        return memoryview(blocks.tobytes())

    def batch(
        self,
        episodes: Sequence[str],
        steps: Sequence[int],
        centers: np.ndarray,
        half_extents: np.ndarray,
        orientations: np.ndarray | None = None,
        *,
        resets: Sequence[bool] | None = None,
        ends: Sequence[bool] | None = None,
        subtasks: Sequence[int | None] | None = None,
    ) -> EncodedFrames:
        """One frame per row (``centers``/``half_extents`` ``[N, M, dim]``, ``orientations``
        ``[N, M, 4]``, read for the layout's oriented objects only) as the ``frames`` field
        of a ``ScoreRequest``, ready for ``RewardClient.score``."""
        n = len(episodes)
        resets = tuple(bool(r) for r in resets) if resets is not None else (False,) * n
        ends = tuple(bool(e) for e in ends) if ends is not None else (False,) * n
        rows = self._rows(centers, half_extents, orientations)
        width = self._block.size
        parts: list[bytes | memoryview] = []
        spans = []
        at = 0
        varint, field, add = _varint, self._episode_field, parts.extend
        for k in range(n):
            head = field(episodes[k])
            step = int(steps[k])
            if step:
                head += _STEP_TAG + varint(step)
            if resets[k]:
                head += _TRUE_RESET
            if subtasks is not None and subtasks[k] is not None:
                head += _SUBTASK_TAG + varint(int(subtasks[k]))  # type: ignore[arg-type]
            tail = _TRUE_END if ends[k] else b""
            size = len(head) + width + len(tail)
            tag = varint(size)
            add((_FRAMES_FIELD, tag, head, rows[k * width : (k + 1) * width], tail))
            at += 1 + len(tag)
            spans.append((at, at + size))
            at += size
        return EncodedFrames(b"".join(parts), tuple(episodes), resets, ends, tuple(spans))

    def encode(self, *args: Any, **kwargs: Any) -> list[bytes]:
        """``batch``'s frames, one serialised ``gordon.v1.Frame`` each."""
        b = self.batch(*args, **kwargs)
        return [b.payload[start:stop] for start, stop in b.spans]

    def frames(self, *args: Any, **kwargs: Any) -> list[pb.Frame]:
        """``encode``'s frames as messages (parsed in C), for ``RewardClient.score``."""
        return [pb.Frame.FromString(b) for b in self.encode(*args, **kwargs)]
