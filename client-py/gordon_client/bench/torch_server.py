"""A grpcio ``gordon.v1.RewardService`` around the PyTorch model: the baseline a research user
would deploy (a dict of episodes under a lock, a thread pool, one forward pass per request).

    python -m gordon_client.bench.torch_server --model models/stub-place1/1 --listen 127.0.0.1:0

prints ``listening on HOST:PORT`` once it serves. Implements ``Score``, ``ScoreStream``,
``DescribeTask`` and ``EndEpisodes`` plus ``grpc.health.v1`` (SERVING once the model loaded);
per-frame errors (unknown episode, unknown class, too many objects, steps out of order) come
back in the frame's result like the Rust server's.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from concurrent import futures
from dataclasses import dataclass, field

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from ..proto import reward_pb2 as pb
from ..proto import reward_pb2_grpc as pb_grpc
from .torch_model import EpisodeActivity, TorchRewardModel


@dataclass
class _Episode:
    activity: EpisodeActivity
    last_step: int
    streak: int = 0
    done: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


def _objects(frame: pb.Frame) -> list[dict]:
    return [
        {"id": o.id, "class": getattr(o, "class"), "robot": o.robot, "center": list(o.center), "half_extents": list(o.half_extents)}
        for o in frame.objects
    ]


class TorchRewardService(pb_grpc.RewardServiceServicer):
    def __init__(self, model: TorchRewardModel) -> None:
        self.model = model
        self.episodes: dict[tuple[str, str], _Episode] = {}
        self.lock = threading.Lock()
        self.hold_frames = int(model.progression.get("hold_frames", 3))
        self.require_rest = bool(model.progression.get("require_rest", True))

    # --- scoring -------------------------------------------------------------------------
    def _score(self, req: pb.ScoreRequest, context: grpc.ServicerContext) -> pb.ScoreResponse:
        if req.task != self.model.task:
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown task '{req.task}'")
        results = [pb.FrameResult() for _ in req.frames]
        rows: list[tuple[int, _Episode, bool]] = []
        objects, flags = [], []
        for i, frame in enumerate(req.frames):
            objs = _objects(frame)
            err = self.model.check(objs)
            if err is not None:
                field_, _, reason = err.partition(": ")
                results[i].error.field, results[i].error.reason = field_, reason
                continue
            key = (req.task, frame.episode_id)
            ep: _Episode | None
            with self.lock:
                if frame.reset:
                    ep = self.episodes[key] = _Episode(self.model.new_episode(), frame.step)
                else:
                    ep = self.episodes.get(key)
            if ep is None:
                results[i].error.field = "episode_id"
                results[i].error.reason = f"unknown episode '{frame.episode_id}': its first frame must set reset=true"
                continue
            with ep.lock:
                if not frame.reset and frame.step <= ep.last_step:
                    results[i].error.field = "step"
                    results[i].error.reason = f"step {frame.step} does not follow step {ep.last_step}"
                    continue
                ep.last_step = frame.step
                flags.append(ep.activity.observe(objs))
                rows.append((i, ep, not ep.activity.moving))
            objects.append(objs)
            if frame.end:
                with self.lock:
                    self.episodes.pop(key, None)
        scores = self.model.score(objects, flags)
        for (i, ep, at_rest), s in zip(rows, scores, strict=True):
            with ep.lock:
                done_now = False
                if not ep.done:
                    ep.streak = ep.streak + 1 if s.goal and (at_rest or not self.require_rest) else 0
                    if ep.streak >= self.hold_frames:
                        done_now, ep.streak, ep.done = True, 0, True
                r = results[i]
                r.reward, r.distance, r.goal_prob, r.goal = s.reward, s.distance, s.goal_prob, s.goal
                r.subtask, r.subtask_done, r.task_done, r.goal_streak = 0, done_now, ep.done, ep.streak
                r.version, r.model_hash = self.model.version, self.model.model_hash
        return pb.ScoreResponse(sequence=req.sequence, results=results)

    def Score(self, request, context):  # noqa: N802 - gRPC method names
        return self._score(request, context)

    def ScoreStream(self, request_iterator, context):  # noqa: N802
        for req in request_iterator:
            yield self._score(req, context)

    # --- metadata ------------------------------------------------------------------------
    def DescribeTask(self, request, context):  # noqa: N802
        if request.task and request.task != self.model.task:
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown task '{request.task}'")
        m, net = self.model, self.model.net
        return pb.DescribeTaskResponse(
            task=m.task,
            box_dim=m.scene.box_dim,
            classes=m.scene.classes,
            version=m.version,
            model_hash=m.model_hash,
            max_objects=m.scene.max_objects,
            beta=net.beta,
            goal_threshold=net.goal_threshold,
            distance_scale=net.distance_scale,
            tasks=[m.task],
        )

    def EndEpisodes(self, request, context):  # noqa: N802
        with self.lock:
            ended = sum(self.episodes.pop((request.task, e), None) is not None for e in request.episode_ids)
        return pb.EndEpisodesResponse(ended=ended)


def serve(model_dir: str, listen: str = "127.0.0.1:0", workers: int = 16) -> tuple[grpc.Server, int]:
    torch.set_num_threads(1)
    model = TorchRewardModel.load(model_dir)
    opts = [("grpc.max_receive_message_length", 16 * 1024 * 1024), ("grpc.max_send_message_length", 16 * 1024 * 1024)]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=workers), options=opts)
    pb_grpc.add_RewardServiceServicer_to_server(TorchRewardService(model), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    port = server.add_insecure_port(listen)
    server.start()
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    return server, port


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m gordon_client.bench.torch_server", description=__doc__)
    p.add_argument("--model", required=True, help="bundle version directory (holds manifest.json)")
    p.add_argument("--listen", default="127.0.0.1:0")
    p.add_argument("--workers", type=int, default=16, help="gRPC thread pool size (>= concurrent streams)")
    a = p.parse_args(argv)
    server, port = serve(a.model, a.listen, a.workers)
    host = a.listen.rsplit(":", 1)[0]
    print(f"listening on {host}:{port}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    server.stop(grace=2).wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
