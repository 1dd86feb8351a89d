"""The GORDON reward model in plain PyTorch: "what a research user would write".

The same architecture as ``core/src/model`` (graph encoder φ, goal classifier c) and the same
scoring as ``core/src/reward.rs``, loading a bundle's own safetensors weights; the per-episode
object activity of ``core/src/activity.rs`` and the graph features of ``core/src/scene.rs``
are ported to numpy (float32, in the same order of operations, so thresholds flip on the same
frames). On the same frame sequences the rewards match the server's to float32 round-off.

    model = TorchRewardModel.load("models/stub-place1/1")
    scores = model.score_episode(frames)        # dataset-format frames of one episode
    # or, streaming, one EpisodeActivity per live episode:
    ep = model.new_episode(); active = ep.observe(objects); model.score([objects], [active])

burn stores a Linear's weight as ``[in, out]`` (PyTorch: ``[out, in]``) and a LayerNorm's
affine parameters as ``gamma``/``beta``; the loader maps both.
"""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

#: Edge features per ordered pair: centre distance and surface gap.
EDGE_FEATURES = 2
#: Logit added to masked keys (finite, like the server: a row with no key is uniform, then zeroed).
MASKED = -1e9

F32 = np.float32


# --- activity (core/src/activity.rs) -----------------------------------------------------


@dataclass(frozen=True)
class ActivityConfig:
    window: int = 40
    threshold: float = 0.005
    smoothing: int = 3
    alpha: float = 2.0


class _Track:
    """Ring of an object's last ``k`` centres (padded to 3D), its run and its sticky flag."""

    __slots__ = ("ring", "seen", "run", "active")

    def __init__(self, window: int) -> None:
        self.ring = np.zeros((max(window, 1), 3), dtype=F32)
        self.seen = 0
        self.run = 0
        self.active = False


def _dist(a: np.ndarray, b: np.ndarray) -> np.float32:
    d = a - b
    return np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


class EpisodeActivity:
    """Activity state of one episode, keyed by object id (paper eq. 3, DESIGN 2.2)."""

    def __init__(self, cfg: ActivityConfig) -> None:
        self.cfg = cfg
        self.threshold = F32(cfg.threshold)
        self.smoothing = max(cfg.smoothing, 1)
        self.tracks: dict[str, _Track] = {}
        #: Whether a non-robot object moved (more than τ of its diagonal) since the previous frame.
        self.moving = False

    def observe(self, objects: Sequence[Mapping[str, Any]]) -> list[bool]:
        """Feeds one frame; returns each object's activity (robots: False)."""
        out: list[bool] = []
        self.moving = False
        for o in objects:
            if o.get("robot", False):
                out.append(False)
                continue
            c = np.zeros(3, dtype=F32)
            center = np.asarray(o["center"], dtype=F32)[:3]
            half = np.asarray(o["half_extents"], dtype=F32)[:3]
            c[: len(center)] = center
            h2 = F32(0.0)
            for v in half:
                h2 = h2 + v * v
            diag = max(F32(2.0) * np.sqrt(h2), F32(1e-9))
            t = self.tracks.get(o["id"])
            if t is None:
                t = self.tracks[o["id"]] = _Track(self.cfg.window)
            k = len(t.ring)
            stepped = t.seen > 0 and bool(_dist(c, t.ring[(t.seen - 1) % k]) / diag > self.threshold)
            if t.seen == 0:
                moved = False
            else:
                # Before k frames of history ring[0] still holds the first frame; after, the
                # slot about to be overwritten holds c_{t-k}.
                ref = t.ring[0] if t.seen < k else t.ring[t.seen % k]
                moved = bool(_dist(c, ref) / diag > self.threshold)
            t.ring[t.seen % k] = c
            t.seen += 1
            t.run = t.run + 1 if moved else 0
            if t.run >= self.smoothing:
                t.active = True
            self.moving |= stepped
            out.append(t.active)
        return out


# --- the networks (core/src/model) ----------------------------------------------------------


def _masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return torch.softmax(logits + (mask - 1.0) * -MASKED, dim=-1) * mask


class GraphTransformerLayer(nn.Module):
    """TransformerConv-style layer: edge features projected into keys and values."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.edge = nn.Linear(EDGE_FEATURES, hidden)
        self.out = nn.Linear(hidden, hidden)
        self.norm1 = nn.LayerNorm(hidden, eps=1e-5)
        self.mlp_in = nn.Linear(hidden, 2 * hidden)
        self.mlp_out = nn.Linear(2 * hidden, hidden)
        self.norm2 = nn.LayerNorm(hidden, eps=1e-5)

    def forward(self, x: torch.Tensor, edges: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        b, n, h = x.shape
        heads, dh = self.heads, h // self.heads

        def split(t: torch.Tensor) -> torch.Tensor:  # [B, N, H] -> [B, heads, N, dh]
            return t.view(b, n, heads, dh).transpose(1, 2)

        q, k, v = split(self.query(x)), split(self.key(x)), split(self.value(x))
        e = self.edge(edges).view(b, n, n, heads, dh).permute(0, 3, 1, 2, 4)  # [B, heads, N, N, dh]
        # logits_ij = q_i · (k_j + e_ij) / √dh
        logits = (q @ k.transpose(2, 3) + (q.unsqueeze(3) * e).sum(-1)) / math.sqrt(dh)
        attn = _masked_softmax(logits, adjacency.expand(b, heads, n, n))
        # out_i = Σ_j a_ij (v_j + e_ij)
        agg = attn @ v + (attn.unsqueeze(-1) * e).sum(3)
        x = self.norm1(x + self.out(agg.transpose(1, 2).reshape(b, n, h)))
        return self.norm2(x + self.mlp_out(F.gelu(self.mlp_in(x))))


class GraphEncoder(nn.Module):
    """φ: class embedding ⊕ box geometry → GraphTransformer layers → weighted pooling → MLP."""

    def __init__(self, num_classes: int, box_dim: int, layers: int, hidden: int, heads: int, class_embedding: int, embedding: int) -> None:
        super().__init__()
        self.class_embedding = nn.Embedding(max(num_classes, 1), class_embedding)
        self.input = nn.Linear(class_embedding + 2 * box_dim, hidden)
        self.layers = nn.ModuleList(GraphTransformerLayer(hidden, heads) for _ in range(layers))
        self.head_in = nn.Linear(hidden, hidden)
        self.head_out = nn.Linear(hidden, embedding)

    def forward(self, class_ids, geometry, edges, node_mask, pool_weight) -> torch.Tensor:
        n = node_mask.shape[1]
        mask3 = node_mask.unsqueeze(2)
        # Robot and padding nodes: features zeroed before message passing.
        features = torch.cat([self.class_embedding(class_ids), geometry], dim=2)
        x = self.input(features * mask3) * mask3
        # Adjacency: both ends real non-robot nodes, no self loops.
        not_self = 1.0 - torch.eye(n, dtype=x.dtype, device=x.device)
        adjacency = (node_mask.unsqueeze(2) * node_mask.unsqueeze(1) * not_self).unsqueeze(1)
        for layer in self.layers:
            x = layer(x, edges, adjacency) * mask3
        # h̄ = Σ w_i h_i / Σ w_i (0 when every weight is 0).
        w = pool_weight.unsqueeze(2)
        pooled = (x * w).sum(1) / w.sum(1).clamp_min(1e-12)
        return self.head_out(torch.relu(self.head_in(pooled)))


class GoalClassifier(nn.Module):
    def __init__(self, embedding: int, hidden: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(embedding, hidden)
        self.logit = nn.Linear(hidden, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.logit(torch.relu(self.hidden(z))).squeeze(-1)


class RewardNet(nn.Module):
    """Encoder + classifier + goal embedding: graphs → (reward, distance, goal_prob)."""

    def __init__(self, manifest: Mapping[str, Any]) -> None:
        super().__init__()
        self.encoder = GraphEncoder(**manifest["encoder"])
        self.classifier = GoalClassifier(**manifest["classifier"])
        self.register_buffer("goal_embedding", torch.zeros(manifest["encoder"]["embedding"]))
        r = manifest["reward"]
        self.distance_scale = float(np.float32(r["distance_scale"]))
        self.beta = float(np.float32(r["beta"]))
        self.goal_threshold = float(np.float32(r["goal_threshold"]))

    def forward(self, class_ids, geometry, edges, node_mask, pool_weight):
        z = self.encoder(class_ids, geometry, edges, node_mask, pool_weight)
        goal_prob = torch.sigmoid(self.classifier(z))
        distance = (z - self.goal_embedding).pow(2).sum(-1).sqrt()
        goal = goal_prob >= self.goal_threshold
        reward = -self.distance_scale * distance + goal.to(z.dtype) * self.beta
        return reward, distance, goal_prob, goal


def _burn_to_torch(state: Mapping[str, torch.Tensor], module: nn.Module) -> dict[str, torch.Tensor]:
    """burn names and layouts → PyTorch's: Linear weights transposed, LayerNorm gamma/beta."""
    linear_weights = {f"{name}.weight" for name, m in module.named_modules() if isinstance(m, nn.Linear)}
    out = {}
    for key, t in state.items():
        key = key.replace(".gamma", ".weight").replace(".beta", ".bias")
        out[key] = t.t().contiguous() if key in linear_weights else t
    return out


# --- graph features (core/src/scene.rs) -----------------------------------------------------


@dataclass
class Scene:
    box_dim: int
    classes: list[str]
    max_objects: int
    origin: np.ndarray
    scale: np.float32

    def __post_init__(self) -> None:
        self.class_index = {c: i for i, c in enumerate(self.classes)}


@dataclass(frozen=True)
class Score:
    reward: float
    distance: float
    goal_prob: float
    goal: bool


class TorchRewardModel:
    """A bundle's reward model on the CPU: graph features in numpy, the networks in torch."""

    def __init__(self, manifest: Mapping[str, Any], encoder_state, goal_state, manifest_hash: str = "") -> None:
        self.manifest = manifest
        self.task = manifest["task"]
        self.version = str(manifest["version"])
        self.model_hash = manifest_hash
        if manifest.get("subtasks"):
            raise ValueError("the torch baseline scores single-stage bundles only")
        s = manifest["scene"]
        self.scene = Scene(s["box_dim"], list(s["classes"]), s["max_objects"], np.asarray(s["origin"], dtype=F32), F32(s["scale"]))
        a = manifest["activity"]
        self.activity = ActivityConfig(a["window"], a["threshold"], a["smoothing"], a["alpha"])
        self.progression = manifest.get("progression", {"hold_frames": 3, "require_rest": True})
        self.net = RewardNet(manifest)
        self.net.encoder.load_state_dict(_burn_to_torch(encoder_state, self.net.encoder), strict=True)
        self.net.classifier.load_state_dict(
            _burn_to_torch(
                {k.removeprefix("classifier."): v for k, v in goal_state.items() if k.startswith("classifier.")}, self.net.classifier
            ),
            strict=True,
        )
        cast(torch.Tensor, self.net.goal_embedding).copy_(goal_state["goal_embedding"])
        self.net.eval()

    @classmethod
    def load(cls, bundle: str | pathlib.Path) -> TorchRewardModel:
        bundle = pathlib.Path(bundle)
        raw = (bundle / "manifest.json").read_bytes()
        manifest = json.loads(raw)
        for name, digest in manifest["files"].items():
            if hashlib.sha256((bundle / name).read_bytes()).hexdigest() != digest:
                raise ValueError(f"{bundle / name}: SHA-256 does not match the manifest")
        enc = load_file(str(bundle / "encoder.safetensors"))
        goal = load_file(str(bundle / "goal.safetensors"))
        return cls(manifest, enc, goal, hashlib.sha256(raw).hexdigest())

    def new_episode(self) -> EpisodeActivity:
        return EpisodeActivity(self.activity)

    def check(self, objects: Sequence[Mapping[str, Any]]) -> str | None:
        """Why the frame cannot be scored ("field: reason"), or None."""
        if len(objects) > self.scene.max_objects:
            return f"objects: {len(objects)} objects, the model takes at most {self.scene.max_objects}"
        for i, o in enumerate(objects):
            if o["class"] not in self.scene.class_index:
                return f"objects[{i}].class: unknown class '{o['class']}'"
            if len(o["center"]) != self.scene.box_dim or len(o["half_extents"]) != self.scene.box_dim:
                return f"objects[{i}].center: a {self.scene.box_dim}D box is expected"
            if not all(math.isfinite(v) for v in (*o["center"], *o["half_extents"])):
                return f"objects[{i}]: not finite"
        return None

    def features(self, frames: Sequence[Sequence[Mapping[str, Any]]], active: Sequence[Sequence[bool]]) -> tuple[torch.Tensor, ...]:
        """Padded graph tensors of a batch: class ids, geometry, edges, node mask, pool weights."""
        b, n, d = len(frames), self.scene.max_objects, self.scene.box_dim
        class_ids = np.zeros((b, n), dtype=np.int64)
        real = np.zeros((b, n), dtype=F32)  # real non-robot node
        pool = np.zeros((b, n), dtype=F32)
        centers = np.zeros((b, n, d), dtype=F32)
        halves = np.zeros((b, n, d), dtype=F32)
        alpha = F32(self.activity.alpha)
        for r, (objects, flags) in enumerate(zip(frames, active, strict=True)):
            for i, o in enumerate(objects):
                class_ids[r, i] = self.scene.class_index.get(o["class"], 0)
                if o.get("robot", False):
                    continue  # masked: zero features, no edges, zero weight
                real[r, i] = 1.0
                pool[r, i] = alpha if flags[i] else 1.0
                centers[r, i] = o["center"]
                halves[r, i] = o["half_extents"]
        inv = F32(1.0) / self.scene.scale
        geometry = np.concatenate([(centers - self.scene.origin) * inv, halves * inv], axis=2) * real[:, :, None]
        dc = centers[:, :, None, :] - centers[:, None, :, :]  # [B, N, N, d]
        dist = np.sqrt((dc * dc).sum(-1))
        gap = np.maximum(np.abs(dc) - halves[:, :, None, :] - halves[:, None, :, :], F32(0.0))
        gap = np.sqrt((gap * gap).sum(-1))
        pair = real[:, :, None] * real[:, None, :] * (1.0 - np.eye(n, dtype=F32))
        edges = np.stack([dist * inv, gap * inv], axis=-1) * pair[..., None]
        return (
            torch.from_numpy(class_ids),
            torch.from_numpy(geometry.astype(F32)),
            torch.from_numpy(edges.astype(F32)),
            torch.from_numpy(real),
            torch.from_numpy(pool),
        )

    @torch.inference_mode()
    def score(self, frames: Sequence[Sequence[Mapping[str, Any]]], active: Sequence[Sequence[bool]]) -> list[Score]:
        """Scores a batch of frames (each a list of objects) given their activity flags."""
        if not frames:
            return []
        reward, distance, goal_prob, goal = self.net(*self.features(frames, active))
        return [Score(*row) for row in zip(reward.tolist(), distance.tolist(), goal_prob.tolist(), goal.tolist(), strict=True)]

    def score_episode(self, frames: Sequence[Mapping[str, Any]]) -> list[Score]:
        """Scores one whole episode (dataset-format frames in order), activity as the server computes it."""
        ep = self.new_episode()
        objects = [f["objects"] for f in frames]
        return self.score(objects, [ep.observe(o) for o in objects])
