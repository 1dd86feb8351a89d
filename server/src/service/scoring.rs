//! Scores a request's frames: validates each frame, advances its episode's activity in
//! request order, then runs one batched forward pass per model. A bad frame gets an error
//! naming the field and never touches its episode's state or its neighbours.

use std::sync::{Arc, Mutex};

use gordon_core::activity::EpisodeActivity;
use gordon_core::scene::{FieldError, GraphBatch};
use gordon_core::ObjectBox;

use super::convert::objects_into;
use super::episodes::{EpisodeState, EpisodeStore};
use super::error::ServiceError;
use super::registry::{LoadedModel, ModelRegistry};
use crate::proto;

#[derive(Debug, Clone)]
pub struct Limits {
    /// Frames in one request.
    pub max_frames: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_frames: 4096 }
    }
}

/// Where each request frame's result comes from.
enum Slot {
    Refused(FieldError),
    Row { batch: usize, row: usize },
}

pub struct Scorer {
    registry: Arc<ModelRegistry>,
    episodes: Mutex<EpisodeStore>,
    limits: Limits,
}

impl Scorer {
    pub fn new(registry: Arc<ModelRegistry>, limits: Limits) -> Self {
        Self { registry, episodes: Mutex::new(EpisodeStore::default()), limits }
    }

    pub fn registry(&self) -> &ModelRegistry {
        &self.registry
    }

    pub fn live_episodes(&self) -> usize {
        self.episodes.lock().map(|e| e.len()).unwrap_or(0)
    }

    fn model(&self, task: &str) -> Result<&Arc<LoadedModel>, ServiceError> {
        if task.is_empty() {
            return Err(ServiceError::InvalidArgument { field: "task", reason: "empty task name".into() });
        }
        self.registry.get(task).ok_or_else(|| ServiceError::UnknownTask { task: task.into(), known: self.registry.tasks().join(", ") })
    }

    /// Scores one request (blocking: run it off the async reactor).
    pub fn score(&self, req: &proto::ScoreRequest) -> Result<proto::ScoreResponse, ServiceError> {
        let active = self.model(&req.task)?.clone();
        if req.frames.is_empty() {
            return Err(ServiceError::InvalidArgument { field: "frames", reason: "no frames".into() });
        }
        if req.frames.len() > self.limits.max_frames {
            return Err(ServiceError::InvalidArgument {
                field: "frames",
                reason: format!("{} frames, at most {} per request", req.frames.len(), self.limits.max_frames),
            });
        }
        let mut batches: Vec<(Arc<LoadedModel>, GraphBatch)> = Vec::new();
        let mut slots = Vec::with_capacity(req.frames.len());
        let mut objects: Vec<ObjectBox> = Vec::new();
        let mut active_flags = Vec::new();
        {
            let mut episodes = self.episodes.lock().map_err(|_| ServiceError::Internal("episode store poisoned".into()))?;
            for frame in &req.frames {
                objects_into(&frame.objects, &mut objects);
                match admit(&mut episodes, &req.task, &active, frame, &objects, &mut active_flags) {
                    Err(e) => slots.push(Slot::Refused(e)),
                    Ok(model) => {
                        let b = match batches.iter().position(|(m, _)| Arc::ptr_eq(m, &model)) {
                            Some(b) => b,
                            None => {
                                batches.push((model.clone(), GraphBatch::new(&model.model.scene)));
                                batches.len() - 1
                            }
                        };
                        let (m, batch) = &mut batches[b];
                        batch.push(&m.model.scene, &objects, &active_flags, m.model.activity.alpha);
                        slots.push(Slot::Row { batch: b, row: batch.len - 1 });
                    }
                }
            }
        }
        let scores: Vec<Vec<gordon_core::FrameScore>> = batches.iter().map(|(m, b)| m.model.score(b)).collect();
        let results = slots
            .into_iter()
            .map(|slot| match slot {
                Slot::Refused(e) => proto::FrameResult {
                    error: Some(proto::FrameError { field: e.field, reason: e.reason }),
                    ..Default::default()
                },
                Slot::Row { batch, row } => {
                    let (m, _) = &batches[batch];
                    let s = scores[batch][row];
                    proto::FrameResult {
                        reward: s.reward,
                        distance: s.distance,
                        goal_prob: s.goal_prob,
                        goal: s.goal,
                        subtask: 0,
                        subtask_done: false,
                        task_done: false,
                        version: m.version.clone(),
                        model_hash: m.hash.clone(),
                        error: None,
                    }
                }
            })
            .collect();
        Ok(proto::ScoreResponse { sequence: req.sequence, results })
    }

    pub fn describe(&self, task: &str) -> Result<proto::DescribeTaskResponse, ServiceError> {
        let m = self.model(task)?;
        let s = &m.model.scene;
        Ok(proto::DescribeTaskResponse {
            task: m.task.clone(),
            box_dim: s.box_dim as u32,
            classes: s.classes.clone(),
            version: m.version.clone(),
            model_hash: m.hash.clone(),
            subtasks: vec![],
            max_objects: s.max_objects as u32,
            beta: m.model.params.beta,
            goal_threshold: m.model.params.goal_threshold,
            distance_scale: m.model.params.distance_scale,
            tasks: self.registry.tasks(),
        })
    }
}

/// Validates a frame against its episode and advances the episode's activity. Returns the
/// model that scores it. State changes only when the frame is accepted.
fn admit(
    episodes: &mut EpisodeStore,
    task: &str,
    active: &Arc<LoadedModel>,
    frame: &proto::Frame,
    objects: &[ObjectBox],
    flags: &mut Vec<bool>,
) -> Result<Arc<LoadedModel>, FieldError> {
    if frame.episode_id.is_empty() {
        return Err(FieldError::new("episode_id", "empty episode id"));
    }
    let known = if frame.reset { None } else { episodes.get_mut(task, &frame.episode_id).map(|s| (s.model.clone(), s.last_step)) };
    let model = match &known {
        Some((model, _)) => model.clone(),
        None if frame.reset => active.clone(),
        None => {
            return Err(FieldError::new(
                "episode_id",
                format!("unknown episode '{}': its first frame must set reset=true", frame.episode_id),
            ))
        }
    };
    model.model.scene.check(objects)?;
    if let Some(sub) = frame.subtask {
        let n = model.manifest.subtasks.len().max(1) as u32;
        if sub >= n {
            return Err(FieldError::new("subtask", format!("subtask {sub} out of range (task has {n})")));
        }
    }
    match known {
        Some((_, last)) if frame.step <= last => {
            return Err(FieldError::new(
                "step",
                format!("step {} does not follow step {last} of episode '{}'", frame.step, frame.episode_id),
            ));
        }
        Some(_) => {}
        None => episodes.insert(
            task,
            &frame.episode_id,
            EpisodeState { activity: EpisodeActivity::new(model.model.activity), last_step: frame.step, subtask: 0, model: model.clone() },
        ),
    }
    let state = episodes.get_mut(task, &frame.episode_id).expect("admitted episode");
    state.last_step = frame.step;
    if let Some(sub) = frame.subtask {
        state.subtask = sub;
    }
    state.activity.observe(objects, flags);
    if frame.end {
        episodes.remove(task, &frame.episode_id);
    }
    Ok(model)
}
