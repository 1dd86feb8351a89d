//! Scores a request's frames: validates each frame, advances its episode's activity in
//! request order, runs batched forward passes, and moves each episode through its
//! subtasks. A bad frame gets an error naming the field and never touches its episode's
//! state or its neighbours.
//!
//! Progression: a frame gets the reward of its episode's current subtask; when that
//! subtask's classifier has fired `hold_frames` consecutive frames, with the scene at rest,
//! the episode advances.
//! Frames of one episode in one request depend on each other through this, so scoring is
//! optimistic: every frame is scored with the subtask its episode is in when the request
//! arrives, then the frames after an advance are re-scored with the next subtask's model
//! (graph features do not depend on the model, so rows are reused). The final rewards are
//! exactly those of scoring the frames one by one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use gordon_core::activity::EpisodeActivity;
use gordon_core::scene::{FieldError, GraphBatch};
use gordon_core::{FrameScore, ObjectBox};

use super::convert::objects_into;
use super::episodes::{EpisodeState, EpisodeStore, Progress};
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

/// An accepted frame waiting for its scores.
struct Pending {
    batch: usize,
    row: usize,
    frame: usize,
    /// Progress of its episode before this frame (a reset frame starts fresh).
    before: Option<Progress>,
    subtask_override: Option<u32>,
    /// No non-robot object moved since the episode's previous frame.
    at_rest: bool,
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
        let mut results: Vec<proto::FrameResult> = vec![proto::FrameResult::default(); req.frames.len()];
        let mut pending: Vec<Pending> = Vec::with_capacity(req.frames.len());
        let mut objects: Vec<ObjectBox> = Vec::new();
        let mut flags = Vec::new();
        {
            let mut episodes = self.lock()?;
            for (i, frame) in req.frames.iter().enumerate() {
                objects_into(&frame.objects, &mut objects);
                match admit(&mut episodes, &req.task, &active, frame, &objects, &mut flags) {
                    Err(e) => results[i].error = Some(proto::FrameError { field: e.field, reason: e.reason }),
                    Ok((model, before, at_rest)) => {
                        let b = match batches.iter().position(|(m, _)| Arc::ptr_eq(m, &model)) {
                            Some(b) => b,
                            None => {
                                batches.push((model.clone(), GraphBatch::new(&model.model.scene)));
                                batches.len() - 1
                            }
                        };
                        let (m, batch) = &mut batches[b];
                        batch.push(&m.model.scene, &objects, &flags, m.model.activity.alpha);
                        pending.push(Pending { batch: b, row: batch.len - 1, frame: i, before, subtask_override: frame.subtask, at_rest });
                    }
                }
            }
        }
        let outcome = progress(&req.frames, &batches, &pending);
        {
            let mut episodes = self.lock()?;
            for (p, (score, subtask, done_now, after)) in pending.iter().zip(outcome) {
                let (m, _) = &batches[p.batch];
                let frame = &req.frames[p.frame];
                results[p.frame] = proto::FrameResult {
                    reward: score.reward,
                    distance: score.distance,
                    goal_prob: score.goal_prob,
                    goal: score.goal,
                    subtask,
                    subtask_done: done_now,
                    task_done: after.done,
                    version: m.version.clone(),
                    model_hash: m.hash.clone(),
                    error: None,
                };
                // The last frame of each episode in the request leaves its progress behind
                // (ended episodes are already gone).
                if let Some(state) = episodes.get_mut(&req.task, &frame.episode_id) {
                    if Arc::ptr_eq(&state.model, m) {
                        state.progress = after;
                    }
                }
            }
        }
        Ok(proto::ScoreResponse { sequence: req.sequence, results })
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, EpisodeStore>, ServiceError> {
        self.episodes.lock().map_err(|_| ServiceError::Internal("episode store poisoned".into()))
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
            subtasks: m
                .manifest
                .subtasks
                .iter()
                .map(|st| proto::Subtask { index: st.index as u32, name: st.name.clone(), goal_threshold: st.reward.goal_threshold })
                .collect(),
            max_objects: s.max_objects as u32,
            beta: m.model.params.beta,
            goal_threshold: m.model.params.goal_threshold,
            distance_scale: m.model.params.distance_scale,
            tasks: self.registry.tasks(),
        })
    }
}

/// Scores every pending frame with its episode's current subtask, re-scoring after
/// advances until the assignment is consistent. Returns per pending frame: the score, the
/// subtask it was scored with, whether it completed that subtask, and the progress after it.
fn progress(frames: &[proto::Frame], batches: &[(Arc<LoadedModel>, GraphBatch)], pending: &[Pending]) -> Vec<(FrameScore, u32, bool, Progress)> {
    let initial = |p: &Pending| p.subtask_override.unwrap_or(p.before.unwrap_or_default().subtask);
    let mut assign: Vec<u32> = pending.iter().map(initial).collect();
    let mut cache: HashMap<(usize, u32, usize), FrameScore> = HashMap::new();
    loop {
        score_missing(batches, pending, &assign, &mut cache);
        let mut state: HashMap<&str, Progress> = HashMap::new();
        let mut out = Vec::with_capacity(pending.len());
        let mut changed = false;
        for (k, p) in pending.iter().enumerate() {
            let (m, _) = &batches[p.batch];
            let ep = frames[p.frame].episode_id.as_str();
            let mut s = match (frames[p.frame].reset, state.get(ep)) {
                (true, _) => Progress::default(),
                (false, Some(s)) => *s,
                (false, None) => p.before.unwrap_or_default(),
            };
            if let Some(o) = p.subtask_override {
                if o != s.subtask {
                    s = Progress { subtask: o, streak: 0, done: false };
                }
            }
            if assign[k] != s.subtask {
                assign[k] = s.subtask;
                changed = true;
            }
            let Some(score) = cache.get(&(p.batch, s.subtask, p.row)).copied() else {
                out.push((FrameScore { reward: 0.0, distance: 0.0, goal_prob: 0.0, goal: false }, s.subtask, false, s));
                continue;
            };
            let subtask = s.subtask;
            let mut done_now = false;
            if !s.done {
                let confirmed = score.goal && (p.at_rest || !m.manifest.progression.require_rest);
                s.streak = if confirmed { s.streak + 1 } else { 0 };
                if s.streak >= m.hold_frames() {
                    done_now = true;
                    s.streak = 0;
                    if (s.subtask as usize) + 1 < m.stages.len() {
                        s.subtask += 1;
                    } else {
                        s.done = true;
                    }
                }
            }
            state.insert(ep, s);
            out.push((score, subtask, done_now, s));
        }
        if !changed {
            return out;
        }
    }
}

/// Runs the forward passes still missing for the current assignment: per (batch, stage),
/// one pass over just the rows that need it.
fn score_missing(batches: &[(Arc<LoadedModel>, GraphBatch)], pending: &[Pending], assign: &[u32], cache: &mut HashMap<(usize, u32, usize), FrameScore>) {
    let mut need: HashMap<(usize, u32), Vec<usize>> = HashMap::new();
    for (p, &s) in pending.iter().zip(assign) {
        if !cache.contains_key(&(p.batch, s, p.row)) {
            need.entry((p.batch, s)).or_default().push(p.row);
        }
    }
    let mut keys: Vec<_> = need.keys().copied().collect();
    keys.sort_unstable();
    for key @ (b, s) in keys {
        let rows = &need[&key];
        let (m, batch) = &batches[b];
        let stage = &m.stages[s as usize];
        let scores = if rows.len() == batch.len {
            stage.score(batch)
        } else {
            let mut sub = GraphBatch::new(&m.model.scene);
            for &r in rows {
                sub.extend_from(batch, r);
            }
            stage.score(&sub)
        };
        for (&r, sc) in rows.iter().zip(scores) {
            cache.insert((b, s, r), sc);
        }
    }
}

/// Validates a frame against its episode and advances the episode's activity. Returns the
/// model that scores it and the episode's progress before the frame (None after a reset).
/// State changes only when the frame is accepted.
fn admit(
    episodes: &mut EpisodeStore,
    task: &str,
    active: &Arc<LoadedModel>,
    frame: &proto::Frame,
    objects: &[ObjectBox],
    flags: &mut Vec<bool>,
) -> Result<(Arc<LoadedModel>, Option<Progress>, bool), FieldError> {
    if frame.episode_id.is_empty() {
        return Err(FieldError::new("episode_id", "empty episode id"));
    }
    let known = if frame.reset { None } else { episodes.get_mut(task, &frame.episode_id).map(|s| (s.model.clone(), s.last_step, s.progress)) };
    let model = match &known {
        Some((model, _, _)) => model.clone(),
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
        let n = model.stages.len() as u32;
        if sub >= n {
            return Err(FieldError::new("subtask", format!("subtask {sub} out of range (task has {n})")));
        }
    }
    let before = match known {
        Some((_, last, _)) if frame.step <= last => {
            return Err(FieldError::new(
                "step",
                format!("step {} does not follow step {last} of episode '{}'", frame.step, frame.episode_id),
            ));
        }
        Some((_, _, progress)) => Some(progress),
        None => {
            episodes.insert(
                task,
                &frame.episode_id,
                EpisodeState { activity: EpisodeActivity::new(model.model.activity), last_step: frame.step, progress: Progress::default(), model: model.clone() },
            );
            None
        }
    };
    let state = episodes.get_mut(task, &frame.episode_id).expect("admitted episode");
    state.last_step = frame.step;
    state.activity.observe(objects, flags);
    let at_rest = !state.activity.moving();
    if frame.end {
        episodes.remove(task, &frame.episode_id);
    }
    Ok((model, before, at_rest))
}
