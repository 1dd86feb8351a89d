//! Validated, proto-free requests, built at the gRPC edge (`grpc.rs`): the batcher and the
//! scorer never see a protobuf. Converting moves the decoded strings and vectors (no copy);
//! a request's objects share one vector, so converting allocates a fixed two vectors per
//! request, whatever its size.
//!
//! What can be checked without the registry or an episode's state is checked here: a
//! frame that fails carries its [`FieldError`] in place of the frame, so one bad frame
//! never fails its neighbours (its error is reported in its result, as before).
use std::ops::Range;

use gordon_core::scene::FieldError;
use gordon_core::ObjectBox;

use crate::proto;

#[derive(Debug, Clone)]
pub struct Limits {
    /// Frames in one request.
    pub max_frames: usize,
    /// Bytes of an episode or object id.
    pub max_id_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_frames: 4096,
            max_id_bytes: 256,
        }
    }
}

/// One frame of an episode; its objects live in the request that holds it.
#[derive(Debug, Clone)]
pub struct FrameRequest {
    pub episode_id: String,
    pub step: u64,
    pub reset: bool,
    pub end: bool,
    /// The caller pins the frame to this subtask.
    pub subtask: Option<u32>,
    objects: Range<usize>,
}

/// Frames and the one vector that holds their objects.
#[derive(Debug, Clone, Default)]
struct FrameSet<F> {
    frames: Vec<F>,
    objects: Vec<ObjectBox>,
}

impl<F> FrameSet<F> {
    fn from_proto(
        frames: Vec<proto::Frame>,
        mut admit: impl FnMut(FrameRequest) -> F,
    ) -> FrameSet<F> {
        let n = frames.iter().map(|f| f.objects.len()).sum();
        let mut objects = Vec::with_capacity(n);
        let frames = frames
            .into_iter()
            .map(|f| {
                let start = objects.len();
                objects.extend(f.objects.into_iter().map(object));
                admit(FrameRequest {
                    episode_id: f.episode_id,
                    step: f.step,
                    reset: f.reset,
                    end: f.end,
                    subtask: f.subtask,
                    objects: start..objects.len(),
                })
            })
            .collect();
        FrameSet { frames, objects }
    }

    fn objects(&self, f: &FrameRequest) -> &[ObjectBox] {
        &self.objects[f.objects.clone()]
    }
}

fn object(o: proto::Object) -> ObjectBox {
    ObjectBox {
        id: o.id,
        class: o.class,
        robot: o.robot,
        center: o.center,
        half_extents: o.half_extents,
        orientation: o.orientation,
    }
}

/// A `Score` request: its frames in order, each accepted so far or refused with the field
/// at fault. Request-level checks (task, frame count) need the registry and are the
/// scorer's.
#[derive(Debug, Clone)]
pub struct ScoreJob {
    pub task: String,
    pub sequence: u64,
    set: FrameSet<Result<FrameRequest, FieldError>>,
}

impl ScoreJob {
    pub fn new(req: proto::ScoreRequest, limits: &Limits) -> Self {
        Self {
            task: req.task,
            sequence: req.sequence,
            set: FrameSet::from_proto(req.frames, |f| check_episode_id(f, limits)),
        }
    }

    pub fn frames(&self) -> &[Result<FrameRequest, FieldError>] {
        &self.set.frames
    }

    pub fn len(&self) -> usize {
        self.set.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.set.frames.is_empty()
    }

    /// The objects of one of this request's frames.
    pub fn objects(&self, f: &FrameRequest) -> &[ObjectBox] {
        self.set.objects(f)
    }
}

impl From<proto::ScoreRequest> for ScoreJob {
    /// With the default limits (benchmarks and tests that score without a server).
    fn from(req: proto::ScoreRequest) -> Self {
        Self::new(req, &Limits::default())
    }
}

fn check_episode_id(f: FrameRequest, limits: &Limits) -> Result<FrameRequest, FieldError> {
    if f.episode_id.is_empty() {
        return Err(FieldError::new("episode_id", "empty episode id"));
    }
    if f.episode_id.len() > limits.max_id_bytes {
        return Err(FieldError::new(
            "episode_id",
            format!(
                "{} bytes, at most {}",
                f.episode_id.len(),
                limits.max_id_bytes
            ),
        ));
    }
    Ok(f)
}

/// One episode of a `ResumeEpisodes` request: its frames since reset and its last progress.
#[derive(Debug, Clone)]
pub struct EpisodeResume {
    pub episode_id: String,
    pub version: String,
    pub model_hash: String,
    pub subtask: u32,
    pub goal_streak: u32,
    pub task_done: bool,
    set: FrameSet<FrameRequest>,
}

impl EpisodeResume {
    pub fn frames(&self) -> &[FrameRequest] {
        &self.set.frames
    }

    pub fn objects(&self, f: &FrameRequest) -> &[ObjectBox] {
        self.set.objects(f)
    }
}

/// A `ResumeEpisodes` request (checked by the scorer, which knows the models).
#[derive(Debug, Clone)]
pub struct ResumeJob {
    pub task: String,
    pub episodes: Vec<EpisodeResume>,
}

impl From<proto::ResumeEpisodesRequest> for ResumeJob {
    fn from(req: proto::ResumeEpisodesRequest) -> Self {
        Self {
            task: req.task,
            episodes: req
                .episodes
                .into_iter()
                .map(|ep| EpisodeResume {
                    episode_id: ep.episode_id,
                    version: ep.version,
                    model_hash: ep.model_hash,
                    subtask: ep.subtask,
                    goal_streak: ep.goal_streak,
                    task_done: ep.task_done,
                    set: FrameSet::from_proto(ep.frames, |f| f),
                })
                .collect(),
        }
    }
}
