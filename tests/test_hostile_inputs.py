"""A seeded suite of 1000+ malformed or hostile Score requests against one real server
(the bundled models): every one must get a *clear* answer.

Clear means: a gRPC error with an expected code (INVALID_ARGUMENT, NOT_FOUND,
RESOURCE_EXHAUSTED) and a short, non-empty message, or a per-frame ``FrameResult.error``
(field and reason set) while the valid neighbour frames of the same request are scored
normally. Never UNKNOWN/INTERNAL, never a NaN reward passed off as a score, never a crash.
The server is checked for health every 100 inputs, and at the end for being alive, for
its memory (RSS growth against a warm-up) and for still scoring a normal request.

Some expectations are choices, stated here so they can be argued with: an empty scene and
huge-but-finite coordinates (1e20, FLOAT32_MAX) may be scored or refused, but a score must
be finite; a 100 kB episode id must be refused (kept, it is held as episode state); an
echoed value must not make a message longer than MAX_TEXT (a 100 kB unknown task name in
the status message exceeds what clients accept in a trailer).

One internal loop over all cases (one channel, one server); a failure lists the count per
category and the first offending cases with the exact status or message.
"""

from __future__ import annotations

import collections
import itertools
import math
import random
import string
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gordon_client.proto import reward_pb2 as pb

from conftest import ROOT, serve

TASK = "stub-place1"
SEED = 0
MIN_CASES = 1000
MAX_MESSAGE = 16 * 1024 * 1024  # the server's default --max-message-bytes
MAX_FRAMES = 4096  # the server's default --max-frames-per-request
# A clear message quotes what it refuses, it does not echo 100 kB back (a gRPC status
# message travels in a trailer, which clients cap at 16 KiB).
MAX_TEXT = 4096
HUGE_ID = 100 * 1024
RSS_GROWTH_LIMIT = 64 * 1024 * 1024
HEALTH_EVERY = 100
REPORT_FIRST = 10

SCORE = "/gordon.v1.RewardService/Score"
DESCRIBE = "/gordon.v1.RewardService/DescribeTask"
C = grpc.StatusCode
REQUEST_CODES = frozenset({C.INVALID_ARGUMENT, C.NOT_FOUND, C.RESOURCE_EXHAUSTED})

# A scene of the stub-place1 task (2D boxes; the gripper is the robot).
SCENE = (
    ("gripper", "gripper", True, (0.2958, 0.5469), (0.04, 0.04)),
    ("red_block", "red_block", False, (0.5657, 0.1558), (0.03, 0.03)),
    ("blue_block", "blue_block", False, (0.4465, 0.3020), (0.03, 0.03)),
    ("red_region", "red_region", False, (0.3132, 0.8242), (0.08, 0.08)),
)
FLOAT32_MAX = 3.4028234663852886e38
# NaN bit patterns: quiet, negative quiet, signalling with a payload.
NANS = tuple(struct.unpack("<f", struct.pack("<I", bits))[0] for bits in (0x7FC00000, 0xFFC00000, 0x7F800001, 0x7FBFFFFF))


# --- talking to the server -------------------------------------------------------------


@dataclass
class Outcome:
    resp: pb.ScoreResponse | None
    code: grpc.StatusCode | None = None
    details: str = ""

    def describe(self) -> str:
        if self.code is None:
            return f"OK with {len(self.resp.results)} results"
        return f"{self.code.name}: {clip(self.details)!r}"


def clip(text: str, n: int = 160) -> str:
    return text if len(text) <= n else f"{text[:n]}…[{len(text)} chars]"


class Rig:
    """One channel to the server: raw-bytes Score, DescribeTask and health."""

    def __init__(self, server) -> None:
        self.server = server
        # No client-side size limits: whatever is refused, the server refuses.
        opts = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", 4 * MAX_MESSAGE)]
        self.channel = grpc.insecure_channel(server.target, options=opts)
        grpc.channel_ready_future(self.channel).result(timeout=10)
        self.raw = self.channel.unary_unary(SCORE, request_serializer=lambda b: b, response_deserializer=lambda b: b)
        self.describe = self.channel.unary_unary(
            DESCRIBE, request_serializer=pb.DescribeTaskRequest.SerializeToString, response_deserializer=pb.DescribeTaskResponse.FromString
        )
        self.health = health_pb2_grpc.HealthStub(self.channel)
        self._ids = itertools.count()
        info = self.describe(pb.DescribeTaskRequest(task=TASK), timeout=10)
        self.box_dim = info.box_dim
        self.classes = list(info.classes)
        self.max_objects = info.max_objects
        # A single-stage model lists no subtasks but still has subtask 0.
        self.subtasks = max(1, len(info.subtasks))
        self.tasks = list(info.tasks)
        self.baseline: float | None = None

    def episode(self, kind: str) -> str:
        return f"{kind}-{next(self._ids)}"

    def send(self, payload: bytes | pb.ScoreRequest, timeout: float = 20) -> Outcome:
        data = payload if isinstance(payload, bytes) else payload.SerializeToString()
        try:
            return Outcome(pb.ScoreResponse.FromString(self.raw(data, timeout=timeout)))
        except grpc.RpcError as e:
            return Outcome(None, e.code(), e.details() or "")

    def good(self) -> pb.Frame:
        """A valid frame of a fresh episode (reset and end: it leaves no state behind)."""
        return frame(self.episode("good"), reset=True, end=True)

    def healthy(self) -> str | None:
        for service in ("", "gordon.v1.RewardService"):
            try:
                status = self.health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status
            except grpc.RpcError as e:
                return f"health check {service!r} failed: {e.code().name}: {e.details()}"
            if status != health_pb2.HealthCheckResponse.SERVING:
                return f"health {service!r} is {health_pb2.HealthCheckResponse.ServingStatus.Name(status)}"
        return None

    def rss(self) -> int:
        for line in open(f"/proc/{self.server.proc.pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS")

    def close(self) -> None:
        self.channel.close()


def obj(oid: str, cls: str, robot: bool = False, center=(0.5, 0.5), half=(0.03, 0.03)) -> pb.Object:
    return pb.Object(id=oid, robot=robot, center=list(center), half_extents=list(half), **{"class": cls})


def scene() -> list[pb.Object]:
    return [obj(oid, cls, robot, c, h) for oid, cls, robot, c, h in SCENE]


def frame(episode: str, step: int = 0, reset: bool = True, end: bool = False, objects=None, subtask: int | None = None) -> pb.Frame:
    f = pb.Frame(episode_id=episode, step=step, reset=reset, end=end, objects=scene() if objects is None else objects)
    if subtask is not None:
        f.subtask = subtask
    return f


# --- what a clear answer is --------------------------------------------------------------


@dataclass(frozen=True)
class Expect:
    """What one frame of a request must get: ``good`` (scored, equal to a fresh standard
    frame), ``scored`` (no error, finite), ``refused`` (an error naming one of ``fields``;
    any field when empty) or ``either`` (a well-formed error or a finite score)."""

    kind: str
    fields: frozenset[str] = frozenset()


GOOD = Expect("good")
SCORED = Expect("scored")
EITHER = Expect("either")


def refused(*fields: str) -> Expect:
    return Expect("refused", frozenset(fields))


def status_problem(out: Outcome, codes: frozenset[grpc.StatusCode], needle: str | None = None) -> str | None:
    names = "/".join(sorted(c.name for c in codes))
    if out.code is None:
        return f"expected {names}, got {out.describe()}"
    if out.code not in codes:
        return f"expected {names}, got {out.describe()}"
    if not out.details.strip():
        return f"{out.code.name} with an empty message"
    if len(out.details) > MAX_TEXT:
        return f"{out.code.name} with a {len(out.details)}-char message: {clip(out.details)!r}"
    if needle is not None and needle not in out.details:
        return f"{out.describe()} does not mention {needle!r}"
    return None


def error_text_problem(r: pb.FrameResult, i: int) -> str | None:
    e = r.error
    if not e.field or not e.reason.strip():
        return f"frame {i}: error with empty field or reason ({e.field!r}, {e.reason!r})"
    if len(e.reason) > MAX_TEXT:
        return f"frame {i}: {e.field}: {len(e.reason)}-char reason {clip(e.reason)!r}"
    if r.reward != 0 or r.distance != 0 or r.goal_prob != 0 or r.version:
        return f"frame {i}: refused ({e.field}) but carries scores (reward={r.reward}, version={r.version!r})"
    return None


def score_problem(r: pb.FrameResult, i: int) -> str | None:
    if r.HasField("error"):
        return f"frame {i}: refused: {r.error.field}: {clip(r.error.reason)!r}"
    if not all(math.isfinite(v) for v in (r.reward, r.distance, r.goal_prob)):
        return f"frame {i}: scored a non-finite result (reward={r.reward}, distance={r.distance}, goal_prob={r.goal_prob})"
    if not r.version or not r.model_hash:
        return f"frame {i}: scored without version/model_hash"
    return None


def frames_problem(rig: Rig, out: Outcome, expects: list[Expect]) -> str | None:
    if out.code is not None:
        return f"request failed: {out.describe()}"
    results = out.resp.results
    if len(results) != len(expects):
        return f"{len(results)} results for {len(expects)} frames"
    for i, (r, ex) in enumerate(zip(results, expects, strict=True)):
        if ex.kind == "refused":
            if not r.HasField("error"):
                return f"frame {i}: scored (reward={r.reward}) instead of refused ({'/'.join(sorted(ex.fields)) or 'any field'})"
            if ex.fields and r.error.field not in ex.fields:
                return f"frame {i}: error {r.error.field}: {clip(r.error.reason)!r}, expected field {'/'.join(sorted(ex.fields))}"
            problem = error_text_problem(r, i)
        elif ex.kind == "either":
            problem = error_text_problem(r, i) if r.HasField("error") else score_problem(r, i)
        else:
            problem = score_problem(r, i)
            if problem is None and ex.kind == "good" and abs(r.reward - rig.baseline) > 1e-5 * max(1.0, abs(rig.baseline)):
                problem = f"frame {i}: valid neighbour scored {r.reward}, a fresh standard frame scores {rig.baseline}"
        if problem:
            return problem
    return None


def around(rig: Rig, rng: random.Random, bad: list[tuple[pb.Frame, Expect]], task: str = TASK) -> tuple[pb.ScoreRequest, list[Expect]]:
    """The bad frames as one block among 1–3 valid neighbours."""
    items = [(rig.good(), GOOD) for _ in range(rng.randint(1, 3))]
    at = rng.randint(0, len(items))
    items[at:at] = bad
    req = pb.ScoreRequest(task=task, sequence=rng.getrandbits(64), frames=[f for f, _ in items])
    return req, [e for _, e in items]


def per_frame(bad: Callable[[Rig], list[tuple[pb.Frame, Expect]]]) -> Callable[[Rig, random.Random], str | None]:
    def run(rig: Rig, rng: random.Random) -> str | None:
        req, expects = around(rig, rng, bad(rig))
        return frames_problem(rig, rig.send(req), expects)

    return run


def request_error(build: Callable[[Rig], bytes | pb.ScoreRequest], codes: frozenset[grpc.StatusCode], needle: str | None = None):
    def run(rig: Rig, rng: random.Random) -> str | None:
        return status_problem(rig.send(build(rig)), codes, needle)

    return run


def raw_problem(rig: Rig, payload: bytes, out: Outcome) -> str | None:
    """Bytes of unknown meaning: a request error with an expected code, or (they happened
    to decode) one well-formed answer per frame."""
    if out.code is not None:
        return status_problem(out, REQUEST_CODES)
    try:
        n = len(pb.ScoreRequest.FromString(payload).frames)
    except Exception:  # python's parser is stricter in places: no count then
        n = len(out.resp.results)
    return frames_problem(rig, out, [EITHER] * n)


# --- the cases ---------------------------------------------------------------------------


@dataclass
class Case:
    category: str
    label: str
    run: Callable[[Rig, random.Random], str | None]
    seed: int


def with_value(objects: list[pb.Object], i: int, name: str, d: int, v: float) -> list[pb.Object]:
    getattr(objects[i], name)[d] = v
    return objects


def base_request(rig: Rig, rng: random.Random) -> pb.ScoreRequest:
    """A valid request to mutate: fresh episodes, some with a subtask or several steps."""
    frames = [rig.good() for _ in range(rng.randint(1, 3))]
    ep = rig.episode("mut")
    frames += [frame(ep, 0, subtask=0), frame(ep, rng.randint(1, 1000), reset=False, end=True)]
    rng.shuffle(frames[:-1])
    return pb.ScoreRequest(task=TASK, sequence=rng.getrandbits(64), frames=frames)


def cases_raw(rng: random.Random) -> Iterator[Case]:
    prefix = b"\x0a" + bytes([len(TASK)]) + TASK.encode()  # field 1 (task) = TASK

    def random_bytes(payload_len: int, with_task: bool):
        def run(rig: Rig, r: random.Random) -> str | None:
            payload = (prefix if with_task else b"") + r.randbytes(payload_len)
            return raw_problem(rig, payload, rig.send(payload))

        return run

    for k in range(200):
        n = rng.randint(0, 16) if k < 40 else rng.randint(17, 512)
        with_task = k % 5 == 4
        yield Case(
            "raw_random_bytes",
            f"{n} random bytes{' after a valid task' if with_task else ''}",
            random_bytes(n, with_task),
            rng.getrandbits(32),
        )

    def truncated(rig: Rig, r: random.Random) -> str | None:
        data = base_request(rig, r).SerializeToString()
        payload = data[: r.randrange(0, len(data))]
        return raw_problem(rig, payload, rig.send(payload))

    for _ in range(100):
        yield Case("raw_truncated", "valid encoding cut short", truncated, rng.getrandbits(32))

    def bitflip(flips: int):
        def run(rig: Rig, r: random.Random) -> str | None:
            data = bytearray(base_request(rig, r).SerializeToString())
            for _ in range(flips):
                data[r.randrange(len(data))] ^= 1 << r.randrange(8)
            payload = bytes(data)
            return raw_problem(rig, payload, rig.send(payload))

        return run

    for _ in range(150):
        flips = rng.randint(1, 8)
        yield Case("raw_bitflip", f"valid encoding with {flips} flipped bits", bitflip(flips), rng.getrandbits(32))


def cases_values(rng: random.Random) -> Iterator[Case]:
    def bad_value(i: int, name: str, d: int, v: float, expect: Expect):
        return per_frame(lambda rig: [(frame(rig.episode("val"), objects=with_value(scene(), i, name, d, v)), expect)])

    for _ in range(100):
        i, d, name = rng.randrange(len(SCENE)), rng.randrange(2), rng.choice(("center", "half_extents"))
        v = rng.choice((math.inf, -math.inf, *NANS))
        field = f"objects[{i}].{name}[{d}]"
        yield Case("non_finite", f"{field}={v}", bad_value(i, name, d, v, refused(field)), rng.getrandbits(32))

    for _ in range(60):
        i, d = rng.randrange(len(SCENE)), rng.randrange(2)
        v = rng.choice((-0.03, -0.1, -1.0, -1e-30, -1e-45, -FLOAT32_MAX))
        field = f"objects[{i}].half_extents[{d}]"
        yield Case("negative_half_extents", f"{field}={v}", bad_value(i, "half_extents", d, v, refused(field)), rng.getrandbits(32))

    # Huge but finite: refused or scored finite, and the episode goes on scoring finite.
    def extreme(i: int, name: str, d: int, v: float):
        def run(rig: Rig, r: random.Random) -> str | None:
            ep = rig.episode("extreme")
            bad = frame(ep, objects=with_value(scene(), i, name, d, v))
            req, expects = around(rig, r, [(bad, EITHER)])
            out = rig.send(req)
            if problem := frames_problem(rig, out, expects):
                return problem
            if out.resp.results[list(req.frames).index(bad)].HasField("error"):
                return None
            follow = pb.ScoreRequest(task=TASK, frames=[frame(ep, 1, reset=False, end=True)])
            if problem := frames_problem(rig, rig.send(follow), [SCORED]):
                return f"next frame of the episode: {problem}"
            return None

        return run

    for _ in range(60):
        i, d, name = rng.randrange(len(SCENE)), rng.randrange(2), rng.choice(("center", "half_extents"))
        v = rng.choice((1e19, 1e20, 1e30, 1e38, FLOAT32_MAX))
        if name == "center" and rng.random() < 0.5:
            v = -v
        yield Case("extreme_finite", f"objects[{i}].{name}[{d}]={v:g}", extreme(i, name, d, v), rng.getrandbits(32))


def cases_shape(rng: random.Random) -> Iterator[Case]:
    for k in range(10):
        task = TASK if k % 2 == 0 else "stub-place3"
        yield Case(
            "empty_frames",
            f"{task} with no frames",
            request_error(lambda rig, t=task: pb.ScoreRequest(task=t), frozenset({C.INVALID_ARGUMENT}), "frames"),
            rng.getrandbits(32),
        )

    for k in range(20):
        robot_only = k % 2 == 1

        def empty(rig: Rig, robot_only=robot_only) -> list[tuple[pb.Frame, Expect]]:
            return [(frame(rig.episode("empty"), objects=scene()[:1] if robot_only else []), EITHER)]

        yield Case("no_objects", "robot only" if robot_only else "no objects", per_frame(empty), rng.getrandbits(32))

    for count in (5, 6, 8, 50, 100, 1000, 10_000, 10_000, 10_000, 10_000, 2_000, 500):

        def many(rig: Rig, count=count) -> list[tuple[pb.Frame, Expect]]:
            extra = [obj(f"x{n}", rig.classes[n % len(rig.classes)], center=(0.5 + n * 1e-5, 0.5)) for n in range(count - len(SCENE))]
            return [(frame(rig.episode("many"), objects=scene() + extra), refused("objects"))]

        yield Case("too_many_objects", f"{count} objects", per_frame(many), rng.getrandbits(32))

    for _ in range(100):
        i = rng.randrange(len(SCENE))
        mode = rng.choice(("center", "half", "all3d"))
        if mode == "center":
            n = rng.choice((0, 1, 3, 4, 7, 64))
            cs, hs = [0.5] * n, [0.03] * n
        elif mode == "half":
            n = rng.choice((0, 1, 3, 4))
            cs, hs = [0.5, 0.5], [0.03] * n
        else:
            i, cs, hs = 0, [0.5, 0.5, 0.5], [0.03, 0.03, 0.03]

        def dims(rig: Rig, i=i, cs=cs, hs=hs, everywhere=mode == "all3d") -> list[tuple[pb.Frame, Expect]]:
            objects = scene()
            for k, o in enumerate(objects):
                if k == i or everywhere:
                    o.ClearField("center")
                    o.ClearField("half_extents")
                    o.center.extend(cs)
                    o.half_extents.extend(hs)
            return [(frame(rig.episode("dim"), objects=objects), refused(f"objects[{i}].center", f"objects[{i}].half_extents"))]

        label = "every object 3D" if mode == "all3d" else f"objects[{i}] center {len(cs)}D, half_extents {len(hs)}D"
        yield Case("wrong_box_dim", label, per_frame(dims), rng.getrandbits(32))

    def subtask(v: int):
        # v < 1000: that far past the task's last subtask; otherwise the value itself.
        def bad(rig: Rig) -> list[tuple[pb.Frame, Expect]]:
            return [(frame(rig.episode("sub"), subtask=rig.subtasks + v if v < 1000 else v), refused("subtask"))]

        return bad

    for _ in range(50):
        v = rng.choice((0, 1, rng.randint(2, 999), 2**31, 2**32 - 1, rng.randint(1000, 2**32 - 1)))
        yield Case("subtask_out_of_range", f"subtask n+{v}" if v < 1000 else f"subtask {v}", per_frame(subtask(v)), rng.getrandbits(32))


def random_name(rng: random.Random, alphabet: str, lo: int = 1, hi: int = 40) -> str:
    return "".join(rng.choice(alphabet) for _ in range(rng.randint(lo, hi)))


def cases_names(rng: random.Random) -> Iterator[Case]:
    weird = ["Stub-place1", "STUB-PLACE1", "stub-place1 ", " stub-place1", "stub-place1\x00", "stub-place", "stub-place2", "stub_place1"]
    weird += ["stub‐place1", "../models/stub-place1", "stub-place1/1", "*", ".", "%s%n", "\u202estub-place1", "ステージ1", "😀" * 10]
    names = weird + [random_name(rng, string.ascii_letters + string.digits + "-_./ ") for _ in range(37)]
    names += ["t" * 1000, "t" * 10_000, "t" * 100_000, random_name(rng, string.ascii_letters, 10_000, 10_000)]
    for name in names:
        if name in ("stub-place1", "stub-place3"):
            continue

        def build(rig: Rig, name=name) -> pb.ScoreRequest:
            return pb.ScoreRequest(task=name, frames=[rig.good()])

        yield Case(
            "unknown_task", clip(repr(name), 40), request_error(build, frozenset({C.NOT_FOUND}), "unknown task"), rng.getrandbits(32)
        )
    yield Case(
        "unknown_task",
        "empty task",
        request_error(lambda rig: pb.ScoreRequest(task="", frames=[rig.good()]), frozenset({C.INVALID_ARGUMENT}), "task"),
        rng.getrandbits(32),
    )

    classes = {c for _, c, _, _, _ in SCENE}
    class_names = ["Red_block", "RED_BLOCK", "red_block ", " gripper", "red-block", "red_block\x00", "", "é", "🧱", "gripper\n"]
    class_names += [random_name(rng, string.ascii_lowercase + "_") for _ in range(67)] + ["c" * 10_000, "c" * 100_000, "ü" * 50_000]
    for cls in class_names:
        if cls in classes:
            continue
        i = rng.randrange(len(SCENE))

        def bad_class(rig: Rig, cls=cls, i=i) -> list[tuple[pb.Frame, Expect]]:
            objects = scene()
            setattr(objects[i], "class", cls)
            return [(frame(rig.episode("cls"), objects=objects), refused(f"objects[{i}].class"))]

        yield Case("unknown_class", f"objects[{i}].class={clip(repr(cls), 40)}", per_frame(bad_class), rng.getrandbits(32))

    for _ in range(60):
        mode = rng.choice(("dup", "dup", "empty", "all"))
        j = rng.randrange(1, len(SCENE))
        i = rng.randrange(j)

        def dup(rig: Rig, mode=mode, i=i, j=j) -> list[tuple[pb.Frame, Expect]]:
            objects = scene()
            if mode == "dup":
                objects[j].id = objects[i].id
                field = f"objects[{j}].id"
            elif mode == "empty":
                objects[i].id = ""
                field = f"objects[{i}].id"
            else:
                for o in objects:
                    o.id = "same"
                field = "objects[1].id"
            return [(frame(rig.episode("ids"), objects=objects), refused(field))]

        label = {"dup": f"objects[{j}].id = objects[{i}].id", "empty": f"objects[{i}].id empty", "all": "every object id 'same'"}[mode]
        yield Case("duplicate_ids", label, per_frame(dup), rng.getrandbits(32))


def cases_episodes(rng: random.Random) -> Iterator[Case]:
    def within(s: int, back: int):
        def bad(rig: Rig) -> list[tuple[pb.Frame, Expect]]:
            ep = rig.episode("steps")
            return [
                (frame(ep, s), SCORED),
                (frame(ep, s - back, reset=False), refused("step")),
                (frame(ep, s + 1, reset=False, end=True), SCORED),
            ]

        return per_frame(bad)

    def across(s: int, back: int):
        def run(rig: Rig, r: random.Random) -> str | None:
            ep = rig.episode("steps")
            if problem := frames_problem(rig, rig.send(pb.ScoreRequest(task=TASK, frames=[frame(ep, s)])), [SCORED]):
                return f"first frame: {problem}"
            req, expects = around(
                rig, r, [(frame(ep, s - back, reset=False), refused("step")), (frame(ep, s + 1, reset=False, end=True), SCORED)]
            )
            return frames_problem(rig, rig.send(req), expects)

        return run

    def unknown(rig: Rig) -> list[tuple[pb.Frame, Expect]]:
        return [(frame(rig.episode("never-reset"), 3, reset=False), refused("episode_id"))]

    def after_end(rig: Rig) -> list[tuple[pb.Frame, Expect]]:
        ep = rig.episode("ended")
        return [(frame(ep, 0), SCORED), (frame(ep, 1, reset=False, end=True), SCORED), (frame(ep, 2, reset=False), refused("episode_id"))]

    def u64_max(rig: Rig) -> list[tuple[pb.Frame, Expect]]:
        ep, top = rig.episode("u64"), 2**64 - 1
        return [(frame(ep, top), SCORED), (frame(ep, top, reset=False), refused("step")), (frame(ep, 0, reset=True, end=True), SCORED)]

    for _ in range(80):
        kind = rng.choice(("backwards", "repeated", "across-backwards", "across-repeated", "unknown", "after-end", "u64-max"))
        s = rng.choice((1, 5, 1000, 2**32, 2**63))
        back = 0 if "repeated" in kind else rng.randint(1, s)
        run = {
            "backwards": within(s, back),
            "repeated": within(s, 0),
            "across-backwards": across(s, back),
            "across-repeated": across(s, 0),
            "unknown": per_frame(unknown),
            "after-end": per_frame(after_end),
            "u64-max": per_frame(u64_max),
        }[kind]
        label = f"{kind} step {s - back} after {s}" if kind.endswith(("backwards", "repeated")) else kind
        yield Case("steps", label, run, rng.getrandbits(32))

    for k in range(20):
        reset, end = bool(k & 1), bool(k & 2)
        sub = 0 if k & 4 else None
        yield Case(
            "empty_episode_id",
            f"reset={reset} end={end}",
            per_frame(lambda rig, reset=reset, end=end, sub=sub: [(frame("", reset=reset, end=end, subtask=sub), refused("episode_id"))]),
            rng.getrandbits(32),
        )

    for k in range(20):
        reset = k % 2 == 0
        style = rng.choice(("ascii", "repeat", "utf8"))
        seed = rng.getrandbits(32)

        def huge(rig: Rig, reset=reset, style=style, seed=seed, size=HUGE_ID) -> list[tuple[pb.Frame, Expect]]:
            r = random.Random(seed)
            head = rig.episode("huge")
            if style == "utf8":
                body = "é" * (size // 2)  # 2 bytes each: 100 kB on the wire
            elif style == "repeat":
                body = "h" * size
            else:
                body = random_name(r, string.ascii_letters + string.digits, size, size)
            return [(frame(f"{head}-{body}", reset=reset), refused("episode_id"))]

        yield Case("huge_episode_id", f"100 kB {style} id, reset={reset}", per_frame(huge), rng.getrandbits(32))


def cases_size(rng: random.Random) -> Iterator[Case]:
    big = MAX_MESSAGE + 1024 * 1024

    def exact(rig: Rig) -> pb.ScoreRequest:
        req = pb.ScoreRequest(task="x" * (MAX_MESSAGE + 1 - 5))  # tag + 4-byte length + body = limit + 1
        assert req.ByteSize() == MAX_MESSAGE + 1, req.ByteSize()
        return req

    def long_center(rig: Rig) -> pb.ScoreRequest:
        objects = scene()
        objects[1].center.extend([0.5] * (big // 4))
        return pb.ScoreRequest(task=TASK, frames=[rig.good(), frame(rig.episode("big"), objects=objects)])

    def many_long_ids(rig: Rig) -> pb.ScoreRequest:
        return pb.ScoreRequest(task=TASK, frames=[frame(f"{n}-" + "i" * (big // 4000), end=True) for n in range(4000)])

    builds = {
        "limit + 1 byte (task)": exact,
        "17 MiB center list": long_center,
        "17 MiB episode id": lambda rig: pb.ScoreRequest(task=TASK, frames=[frame("e" * big)]),
        "17 MiB task name": lambda rig: pb.ScoreRequest(task="t" * big, frames=[rig.good()]),
        "4000 frames of 4 kB ids": many_long_ids,
        "17 MiB of random bytes": lambda rig: random.Random(1).randbytes(big),
    }
    for label, build in builds.items():
        yield Case("oversized_message", label, request_error(build, frozenset({C.RESOURCE_EXHAUSTED})), rng.getrandbits(32))

    def frames_of(n: int, empty: bool):
        return lambda rig: pb.ScoreRequest(task=TASK, frames=[pb.Frame() if empty else rig.good() for _ in range(n)])

    for n, empty in ((MAX_FRAMES + 1, False), (MAX_FRAMES + 1, True), (MAX_FRAMES + 4, False), (5000, False), (10_000, True)):
        yield Case(
            "too_many_frames",
            f"{n} {'empty ' if empty else ''}frames",
            request_error(frames_of(n, empty), frozenset({C.INVALID_ARGUMENT, C.RESOURCE_EXHAUSTED}), "frames"),
            rng.getrandbits(32),
        )

    def at_limit(rig: Rig, r: random.Random) -> str | None:
        return frames_problem(rig, rig.send(frames_of(MAX_FRAMES, False)(rig)), [GOOD] * MAX_FRAMES)

    yield Case("too_many_frames", f"{MAX_FRAMES} frames (the limit) are all scored", at_limit, rng.getrandbits(32))

    # Requests under the limit whose refusals would echo back more than the limit.
    def echo(kind: str):
        def run(rig: Rig, r: random.Random) -> str | None:
            out = rig.send(echo_request(kind, MAX_MESSAGE - 16 * 1024))
            field = "objects[0].class" if kind == "class" else "episode_id"
            return status_problem(out, REQUEST_CODES) if out.code is not None else frames_problem(rig, out, [refused(field)] * MAX_FRAMES)

        return run

    yield Case("echo_amplification", "4096 frames, each an unknown ~4 kB class", echo("class"), rng.getrandbits(32))
    yield Case("echo_amplification", "4096 frames, each an unknown ~4 kB episode id", echo("episode"), rng.getrandbits(32))


def echo_request(kind: str, budget: int) -> pb.ScoreRequest:
    """MAX_FRAMES frames, each refused for a long unknown class or episode id (quoted in the
    reason), as large as fits in ``budget`` bytes."""

    def build(n: int) -> pb.ScoreRequest:
        if kind == "class":
            fs = [frame(f"a{k}", objects=[obj("o", "u" * n)]) for k in range(MAX_FRAMES)]
        else:
            fs = [frame(f"{k}-" + "v" * n, reset=False, objects=[obj("o", "red_block")]) for k in range(MAX_FRAMES)]
        return pb.ScoreRequest(task=TASK, frames=fs)

    n = budget // MAX_FRAMES
    while (req := build(n)).ByteSize() > budget:
        n -= -(-(req.ByteSize() - budget) // MAX_FRAMES)  # bytes per frame over, rounded up
    return req


def all_cases() -> list[Case]:
    rng = random.Random(SEED)
    cases = [c for gen in (cases_raw, cases_values, cases_shape, cases_names, cases_episodes, cases_size) for c in gen(rng)]
    rng.shuffle(cases)
    return cases


# --- the test ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig():
    with serve(ROOT / "models") as server:
        r = Rig(server)
        try:
            yield r
        finally:
            r.close()


def warm_up(rig: Rig) -> int:
    """Normal traffic, then the largest request shapes of the suite a few times: one 16 MiB
    request takes a few times its size at its peak, which the allocator keeps (per thread
    arena). With that high-water mark in the baseline, the RSS check measures what grows
    with the number of inputs (leaked state), not the peak of one big request. Returns the
    highest RSS seen after a warm-up request (where in its arenas' cycle one sample falls
    varies by tens of MiB)."""
    first = rig.send(pb.ScoreRequest(task=TASK, frames=[rig.good()]))
    assert first.code is None and not first.resp.results[0].HasField("error"), first.describe()
    rig.baseline = first.resp.results[0].reward
    for n in (1, 2, 8, 64, 256, MAX_FRAMES):
        out = rig.send(pb.ScoreRequest(task=TASK, frames=[rig.good() for _ in range(n)]))
        assert frames_problem(rig, out, [GOOD] * n) is None, out.describe()
    big = [echo_request("class", MAX_MESSAGE - 16 * 1024), echo_request("episode", MAX_MESSAGE - 16 * 1024)]
    big += [echo_request("class", MAX_MESSAGE - 2 * 1024 * 1024), pb.ScoreRequest(task=TASK, frames=[frame("w" * (MAX_MESSAGE + 1))])]
    big += [pb.ScoreRequest(task=TASK, frames=[rig.good() for _ in range(MAX_FRAMES + 1)])]
    rss = rig.rss()
    for _ in range(3):
        for req in big:
            rig.send(req)  # answers are the cases' business
            rss = max(rss, rig.rss())
    return rss


def test_hostile_inputs(rig):
    assert rig.box_dim == 2 and {c for _, c, _, _, _ in SCENE} <= set(rig.classes), (rig.box_dim, rig.classes)
    assert len(SCENE) <= rig.max_objects < 5, rig.max_objects  # too_many_objects starts at 5
    cases = all_cases()
    assert len(cases) >= MIN_CASES, len(cases)
    rss_before = warm_up(rig)

    started = time.monotonic()
    tally: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    failures: list[str] = []
    died = None
    for n, case in enumerate(cases, 1):
        try:
            problem = case.run(rig, random.Random(case.seed))
        except Exception as e:  # a case that blows up is a failure of that case
            problem = f"raised {type(e).__name__}: {clip(str(e))}"
        tally[case.category]["fail" if problem else "pass"] += 1
        if problem:
            failures.append(f"[{case.category}] #{n} {case.label}: {problem}")
        if rig.server.proc.poll() is not None:
            died = f"server exited ({rig.server.proc.returncode}) after case #{n} [{case.category}] {case.label}"
            break
        if n % HEALTH_EVERY == 0 and (problem := rig.healthy()):
            failures.append(f"[health] after case #{n}: {problem}")
            tally["health"]["fail"] += 1
    elapsed = time.monotonic() - started

    end: list[str] = []
    growth = 0
    if died or rig.server.proc.poll() is not None:
        end.append((died or f"server exited ({rig.server.proc.returncode}) by the end") + "\n" + rig.server.log[-3000:])
    else:
        if problem := rig.healthy():
            end.append(f"at the end: {problem}")
        growth = rig.rss() - rss_before
        if growth >= RSS_GROWTH_LIMIT:
            end.append(f"RSS grew by {growth / 2**20:.1f} MiB (limit {RSS_GROWTH_LIMIT / 2**20:.0f} MiB)")
        out = rig.send(pb.ScoreRequest(task=TASK, frames=[rig.good(), rig.good()]))
        if problem := frames_problem(rig, out, [GOOD, GOOD]):
            end.append(f"a normal request after the abuse: {problem}")
        for line in rig.server.log.splitlines():
            if "panicked" in line:
                end.append(f"server log: {clip(line, 300)}")

    summary = "\n".join(
        f"  {cat:24} pass {c['pass']:4}  fail {c['fail']:4}" for cat, c in sorted(tally.items(), key=lambda kv: (-kv[1]["fail"], kv[0]))
    )
    print(f"\n{len(cases)} hostile inputs in {elapsed:.1f} s, {len(failures)} failed, RSS {growth / 2**20:+.1f} MiB\n{summary}")
    for f in failures:
        print("  " + f)
    shown = "\n".join("  " + f for f in failures[:REPORT_FIRST])
    first_of = {}
    for f in failures:
        first_of.setdefault(f[1 : f.index("]")], f)
    per_category = "\n".join("  " + f for f in first_of.values())
    assert not failures and not end, (
        f"{len(failures)} of {len(cases)} hostile inputs got an unclear answer\n{summary}\n"
        f"first {REPORT_FIRST}:\n{shown}\nfirst per failing category:\n{per_category}\n" + "\n".join(end)
    )
