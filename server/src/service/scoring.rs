//! Scores batches of requests: validates each frame, advances its episode's activity in
//! arrival order, runs one forward pass per (model, stage) over every request in the
//! batch, and moves each episode through its subtasks. A bad frame gets an error naming
//! the field and never touches its episode's state or its neighbours.
//!
//! Progression: a frame gets the reward of its episode's current subtask; when that
//! subtask's classifier has fired `hold_frames` consecutive frames, with the scene at rest,
//! the episode advances.
//! Frames of one episode in one batch depend on each other through this, so scoring is
//! optimistic: every frame is scored with the subtask its episode is in when the batch
//! starts, then the frames after an advance are re-scored with the next subtask's model
//! (graph features do not depend on the model, so rows are reused). The final rewards are
//! exactly those of scoring the frames one by one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use gordon_core::scene::{clip, FieldError, GraphBatch};
use gordon_core::{FrameScore, ObjectBox};

use super::convert::objects_into;
use super::episodes::{EpisodeLimits, EpisodeState, EpisodeStore, Eviction, Progress};
use super::error::ServiceError;
use super::metrics::Metrics;
use super::registry::{LoadedModel, ModelRegistry};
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

/// An accepted frame waiting for its scores.
struct Pending {
    req: usize,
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
    metrics: Arc<Metrics>,
    /// Reusable scoring buffers, one per batch in flight.
    buffers: Mutex<Vec<Buffers>>,
}

impl Scorer {
    pub fn new(
        registry: Arc<ModelRegistry>,
        limits: Limits,
        episode_limits: EpisodeLimits,
        metrics: Arc<Metrics>,
    ) -> Self {
        Self {
            registry,
            episodes: Mutex::new(EpisodeStore::new(episode_limits)),
            limits,
            metrics,
            buffers: Mutex::new(Vec::new()),
        }
    }

    pub fn registry(&self) -> &Arc<ModelRegistry> {
        &self.registry
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    pub fn live_episodes(&self) -> usize {
        self.episodes.lock().map(|e| e.len()).unwrap_or(0)
    }

    /// Live episodes per loaded model.
    pub fn episodes_by_model(&self) -> Vec<(Arc<LoadedModel>, usize)> {
        self.episodes
            .lock()
            .map(|e| e.count_by_model())
            .unwrap_or_default()
    }

    fn model(&self, task: &str) -> Result<Arc<LoadedModel>, ServiceError> {
        if !self.registry.is_ready() {
            return Err(ServiceError::Unavailable("models are still loading".into()));
        }
        if task.is_empty() {
            return Err(ServiceError::InvalidArgument {
                field: "task",
                reason: "empty task name".into(),
            });
        }
        self.registry
            .active(task)
            .ok_or_else(|| ServiceError::UnknownTask {
                task: clip(task),
                known: self.registry.tasks().join(", "),
            })
    }

    /// Request-level checks, done when a request is queued and again when it is scored;
    /// returns the task's active model.
    pub fn check(&self, req: &proto::ScoreRequest) -> Result<Arc<LoadedModel>, ServiceError> {
        let model = self.model(&req.task)?;
        if req.frames.is_empty() {
            return Err(ServiceError::InvalidArgument {
                field: "frames",
                reason: "no frames".into(),
            });
        }
        if req.frames.len() > self.limits.max_frames {
            return Err(ServiceError::InvalidArgument {
                field: "frames",
                reason: format!(
                    "{} frames, at most {} per request",
                    req.frames.len(),
                    self.limits.max_frames
                ),
            });
        }
        Ok(model)
    }

    /// Scores one request on its own (blocking).
    pub fn score(&self, req: &proto::ScoreRequest) -> Result<proto::ScoreResponse, ServiceError> {
        self.score_batch(&[req])
            .pop()
            .expect("one result per request")
    }

    /// Scores several requests as one batch, in order (blocking: run it off the reactor).
    /// The result is the same as scoring them one after the other.
    pub fn score_batch(
        &self,
        reqs: &[&proto::ScoreRequest],
    ) -> Vec<Result<proto::ScoreResponse, ServiceError>> {
        let mut out: Vec<Result<proto::ScoreResponse, ServiceError>> =
            Vec::with_capacity(reqs.len());
        let mut actives: Vec<Option<Arc<LoadedModel>>> = Vec::with_capacity(reqs.len());
        for req in reqs {
            match self.check(req) {
                Ok(m) => {
                    out.push(Ok(proto::ScoreResponse {
                        sequence: req.sequence,
                        results: vec![proto::FrameResult::default(); req.frames.len()],
                    }));
                    actives.push(Some(m));
                }
                Err(e) => {
                    out.push(Err(e));
                    actives.push(None);
                }
            }
        }
        let mut batches: Vec<(Arc<LoadedModel>, GraphBatch)> = Vec::new();
        let mut pending: Vec<Pending> = Vec::new();
        let mut objects: Vec<ObjectBox> = Vec::new();
        let mut flags = Vec::new();
        let mut refused: Vec<(usize, &'static str)> = Vec::new();
        let Ok(mut episodes) = self.lock() else {
            return reqs
                .iter()
                .map(|_| Err(ServiceError::Internal("episode store poisoned".into())))
                .collect();
        };
        let now = Instant::now();
        for (r, req) in reqs.iter().enumerate() {
            let Some(active) = &actives[r] else { continue };
            let Ok(resp) = &mut out[r] else { continue };
            for (i, frame) in req.frames.iter().enumerate() {
                objects_into(&frame.objects, &mut objects);
                match admit(
                    &mut episodes,
                    &self.limits,
                    &req.task,
                    active,
                    frame,
                    &objects,
                    &mut flags,
                    now,
                ) {
                    Err(e) => {
                        refused.push((r, error_reason(&e.field)));
                        resp.results[i].error = Some(proto::FrameError {
                            field: e.field,
                            reason: e.reason,
                        });
                    }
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
                        pending.push(Pending {
                            req: r,
                            batch: b,
                            row: batch.len - 1,
                            frame: i,
                            before,
                            subtask_override: frame.subtask,
                            at_rest,
                        });
                    }
                }
            }
        }
        drop(episodes);
        let mut buffers = self
            .buffers
            .lock()
            .ok()
            .and_then(|mut b| b.pop())
            .unwrap_or_default();
        let outcome = progress(&mut buffers, reqs, &batches, &pending);
        if let Ok(mut b) = self.buffers.lock() {
            b.push(buffers);
        }
        if let Ok(mut episodes) = self.lock() {
            for (p, (score, subtask, done_now, after)) in pending.iter().zip(&outcome) {
                let (m, _) = &batches[p.batch];
                let frame = &reqs[p.req].frames[p.frame];
                if let Ok(resp) = &mut out[p.req] {
                    if !(score.reward.is_finite()
                        && score.distance.is_finite()
                        && score.goal_prob.is_finite())
                    {
                        // Never hand a NaN to an RL learner: refuse the frame instead.
                        resp.results[p.frame].error = Some(proto::FrameError {
                            field: "objects".into(),
                            reason: "the model produced a non-finite score for this scene".into(),
                        });
                        continue;
                    }
                    resp.results[p.frame] = proto::FrameResult {
                        reward: score.reward,
                        distance: score.distance,
                        goal_prob: score.goal_prob,
                        goal: score.goal,
                        subtask: *subtask,
                        subtask_done: *done_now,
                        task_done: after.done,
                        version: m.version_bytes.clone(),
                        model_hash: m.hash_bytes.clone(),
                        error: None,
                        goal_streak: after.streak,
                    };
                }
                // The last frame of each episode in the batch leaves its progress behind
                // (ended episodes are already gone).
                if let Some(state) = episodes.get_mut(&reqs[p.req].task, &frame.episode_id) {
                    if Arc::ptr_eq(&state.model, m) {
                        state.progress = *after;
                    }
                }
            }
            self.metrics.episodes_changed(&mut episodes);
        }
        self.metrics.record_frames(
            &batches,
            pending
                .iter()
                .map(|p| p.batch)
                .zip(outcome.iter().map(|o| o.0.reward)),
        );
        for (r, reason) in refused {
            self.metrics.frame_error(&reqs[r].task, reason);
        }
        out
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, EpisodeStore>, ServiceError> {
        self.episodes
            .lock()
            .map_err(|_| ServiceError::Internal("episode store poisoned".into()))
    }

    /// Evicts idle episodes.
    pub fn sweep(&self) {
        if let Ok(mut e) = self.lock() {
            e.sweep(Instant::now());
            self.metrics.episodes_changed(&mut e);
        }
    }

    /// Ends episodes explicitly; returns how many were live.
    pub fn end_episodes(&self, req: &proto::EndEpisodesRequest) -> Result<u32, ServiceError> {
        self.model(&req.task)?;
        let mut e = self.lock()?;
        let n = req
            .episode_ids
            .iter()
            .filter(|id| e.remove(&req.task, id).is_some())
            .count();
        self.metrics.episodes_changed(&mut e);
        Ok(n as u32)
    }

    /// Rebuilds episodes from their frames since reset and their last progress (after a
    /// client reconnects, e.g. to a restarted server). Per episode: None when resumed.
    pub fn resume(
        &self,
        req: &proto::ResumeEpisodesRequest,
    ) -> Result<Vec<Option<proto::FrameError>>, ServiceError> {
        self.model(&req.task)?;
        let snapshot = self.registry.snapshot();
        let mut objects = Vec::new();
        let mut flags = Vec::new();
        let now = Instant::now();
        let mut e = self.lock()?;
        let out = req
            .episodes
            .iter()
            .enumerate()
            .map(|(k, ep)| {
                let field = |f: &str| format!("episodes[{k}].{f}");
                let fail = |f: String, reason: String| Some(proto::FrameError { field: f, reason });
                let Some(model) = snapshot.version(&req.task, &ep.version) else {
                    return fail(
                        field("version"),
                        format!("{} version '{}' is not loaded", req.task, ep.version),
                    );
                };
                if model.hash != ep.model_hash {
                    return fail(
                        field("model_hash"),
                        format!(
                            "{} version {} has hash {}, not {}",
                            req.task, ep.version, model.hash, ep.model_hash
                        ),
                    );
                }
                if ep.episode_id.is_empty() || ep.episode_id.len() > self.limits.max_id_bytes {
                    return fail(
                        field("episode_id"),
                        format!("must be 1..={} bytes", self.limits.max_id_bytes),
                    );
                }
                if ep.frames.is_empty() || !ep.frames[0].reset {
                    return fail(
                        field("frames"),
                        "the frames since the episode's reset, the first with reset=true".into(),
                    );
                }
                if ep.subtask as usize >= model.stages.len() {
                    return fail(
                        field("subtask"),
                        format!(
                            "subtask {} out of range (task has {})",
                            ep.subtask,
                            model.stages.len()
                        ),
                    );
                }
                let mut state = EpisodeState::new(model.clone(), ep.frames[0].step, now);
                for (j, frame) in ep.frames.iter().enumerate() {
                    objects_into(&frame.objects, &mut objects);
                    if let Err(fe) =
                        check_frame(&self.limits, model, &state, frame, &objects, j > 0)
                    {
                        return fail(format!("episodes[{k}].frames[{j}].{}", fe.field), fe.reason);
                    }
                    state.last_step = frame.step;
                    state.activity.observe(&objects, &mut flags);
                }
                state.progress = Progress {
                    subtask: ep.subtask,
                    streak: ep.goal_streak,
                    done: ep.task_done,
                };
                e.insert(&req.task, &ep.episode_id, state);
                None
            })
            .collect();
        self.metrics.episodes_changed(&mut e);
        Ok(out)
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
                .map(|st| proto::Subtask {
                    index: st.index as u32,
                    name: st.name.clone(),
                    goal_threshold: st.reward.goal_threshold,
                })
                .collect(),
            max_objects: s.max_objects as u32,
            beta: m.model.params.beta,
            goal_threshold: m.model.params.goal_threshold,
            distance_scale: m.model.params.distance_scale,
            tasks: self.registry.tasks(),
        })
    }
}

/// A bounded label for a refused frame: its field without indices (`objects[].center[]`).
fn error_reason(field: &str) -> &'static str {
    const KNOWN: &[&str] = &[
        "episode_id",
        "step",
        "subtask",
        "objects",
        "id",
        "class",
        "center",
        "half_extents",
        "orientation",
    ];
    let last = field.rsplit('.').next().unwrap_or(field);
    let base = last.split('[').next().unwrap_or(last);
    KNOWN
        .iter()
        .find(|k| **k == base)
        .copied()
        .unwrap_or("other")
}

/// Scores every pending frame with its episode's current subtask, re-scoring after
/// advances until the assignment is consistent. Returns per pending frame: the score, the
/// subtask it was scored with, whether it completed that subtask, and the progress after it.
fn progress(
    buffers: &mut Buffers,
    reqs: &[&proto::ScoreRequest],
    batches: &[(Arc<LoadedModel>, GraphBatch)],
    pending: &[Pending],
) -> Vec<(FrameScore, u32, bool, Progress)> {
    let initial = |p: &Pending| {
        p.subtask_override
            .unwrap_or(p.before.unwrap_or_default().subtask)
    };
    let mut assign: Vec<u32> = pending.iter().map(initial).collect();
    let mut cache: HashMap<(usize, u32, usize), FrameScore> = HashMap::new();
    loop {
        score_missing(buffers, batches, pending, &assign, &mut cache);
        let mut state: HashMap<(&str, &str), Progress> = HashMap::new();
        let mut out = Vec::with_capacity(pending.len());
        let mut changed = false;
        for (k, p) in pending.iter().enumerate() {
            let (m, _) = &batches[p.batch];
            let frame = &reqs[p.req].frames[p.frame];
            let key = (reqs[p.req].task.as_str(), frame.episode_id.as_str());
            let mut s = match (frame.reset, state.get(&key)) {
                (true, _) => Progress::default(),
                (false, Some(s)) => *s,
                (false, None) => p.before.unwrap_or_default(),
            };
            if let Some(o) = p.subtask_override {
                if o != s.subtask {
                    s = Progress {
                        subtask: o,
                        streak: 0,
                        done: false,
                    };
                }
            }
            if assign[k] != s.subtask {
                assign[k] = s.subtask;
                changed = true;
            }
            let Some(score) = cache.get(&(p.batch, s.subtask, p.row)).copied() else {
                out.push((
                    FrameScore {
                        reward: 0.0,
                        distance: 0.0,
                        goal_prob: 0.0,
                        goal: false,
                    },
                    s.subtask,
                    false,
                    s,
                ));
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
            state.insert(key, s);
            out.push((score, subtask, done_now, s));
        }
        if !changed {
            return out;
        }
    }
}

/// The fast path's buffers and a score buffer, grown once and reused: one set per batch in
/// flight (at most the number of scoring workers), whatever thread scores it.
type Buffers = (gordon_core::fast::Scratch, Vec<FrameScore>);

/// Runs the forward passes still missing for the current assignment: per (batch, stage),
/// one pass over just the rows that need it, on the fast CPU path.
fn score_missing(
    buffers: &mut Buffers,
    batches: &[(Arc<LoadedModel>, GraphBatch)],
    pending: &[Pending],
    assign: &[u32],
    cache: &mut HashMap<(usize, u32, usize), FrameScore>,
) {
    let mut need: HashMap<(usize, u32), Vec<usize>> = HashMap::new();
    for (p, &s) in pending.iter().zip(assign) {
        if !cache.contains_key(&(p.batch, s, p.row)) {
            need.entry((p.batch, s)).or_default().push(p.row);
        }
    }
    let mut keys: Vec<_> = need.keys().copied().collect();
    keys.sort_unstable();
    let (scratch, scores) = buffers;
    for key @ (b, s) in keys {
        let rows = &need[&key];
        let (m, batch) = &batches[b];
        let stage = &m.stages[s as usize];
        if rows.len() == batch.len {
            stage.score_fast(batch, scratch, scores);
        } else {
            let mut sub = GraphBatch::new(&m.model.scene);
            for &r in rows {
                sub.extend_from(batch, r);
            }
            stage.score_fast(&sub, scratch, scores);
        }
        for (&r, sc) in rows.iter().zip(scores.iter()) {
            cache.insert((b, s, r), *sc);
        }
    }
}

/// Checks a frame against its model and its episode's state (ids, scene, subtask, step
/// order, the episode's object-id budget). `follows`: the frame must come after the
/// episode's last step.
fn check_frame(
    limits: &Limits,
    model: &LoadedModel,
    state: &EpisodeState,
    frame: &proto::Frame,
    objects: &[ObjectBox],
    follows: bool,
) -> Result<(), FieldError> {
    for (i, o) in objects.iter().enumerate() {
        if o.id.len() > limits.max_id_bytes {
            return Err(FieldError::new(
                format!("objects[{i}].id"),
                format!("{} bytes, at most {}", o.id.len(), limits.max_id_bytes),
            ));
        }
    }
    model.model.scene.check(objects)?;
    if let Some(sub) = frame.subtask {
        let n = model.stages.len() as u32;
        if sub >= n {
            return Err(FieldError::new(
                "subtask",
                format!("subtask {sub} out of range (task has {n})"),
            ));
        }
    }
    if follows && frame.step <= state.last_step {
        return Err(FieldError::new(
            "step",
            format!(
                "step {} does not follow step {} of episode '{}'",
                frame.step, state.last_step, frame.episode_id
            ),
        ));
    }
    // Tracks are allocated per object id: an episode may not grow them without bound.
    let budget = 2 * model.model.scene.max_objects;
    let new_ids = objects
        .iter()
        .filter(|o| !o.robot && !state.activity.knows(&o.id))
        .count();
    if state.activity.tracks() + new_ids > budget {
        return Err(FieldError::new(
            "objects",
            format!(
                "the episode would track {} distinct object ids, at most {budget}",
                state.activity.tracks() + new_ids
            ),
        ));
    }
    Ok(())
}

/// Validates a frame against its episode and advances the episode's activity. Returns the
/// model that scores it and the episode's progress before the frame (None after a reset).
/// State changes only when the frame is accepted.
#[allow(clippy::too_many_arguments)]
fn admit(
    episodes: &mut EpisodeStore,
    limits: &Limits,
    task: &str,
    active: &Arc<LoadedModel>,
    frame: &proto::Frame,
    objects: &[ObjectBox],
    flags: &mut Vec<bool>,
    now: Instant,
) -> Result<(Arc<LoadedModel>, Option<Progress>, bool), FieldError> {
    if frame.episode_id.is_empty() {
        return Err(FieldError::new("episode_id", "empty episode id"));
    }
    if frame.episode_id.len() > limits.max_id_bytes {
        return Err(FieldError::new(
            "episode_id",
            format!(
                "{} bytes, at most {}",
                frame.episode_id.len(),
                limits.max_id_bytes
            ),
        ));
    }
    let before = if frame.reset {
        let fresh = EpisodeState::new(active.clone(), frame.step, now);
        check_frame(limits, active, &fresh, frame, objects, false)?;
        episodes.insert(task, &frame.episode_id, fresh);
        None
    } else {
        let Some(state) = episodes.get_mut(task, &frame.episode_id) else {
            let reason = match episodes.eviction(task, &frame.episode_id) {
                Some(Eviction::Idle) => format!(
                    "episode '{}' was evicted after {} s idle; start it again with reset=true",
                    frame.episode_id,
                    episodes.limits().idle_ttl.as_secs_f64()
                ),
                Some(Eviction::Capacity) => format!(
                    "episode '{}' was evicted: the server's episode limit ({} episodes, {} MiB) was reached; start it again with reset=true",
                    frame.episode_id,
                    episodes.limits().max_episodes,
                    episodes.limits().max_bytes >> 20
                ),
                None => format!("unknown episode '{}': its first frame must set reset=true", frame.episode_id),
            };
            return Err(FieldError::new("episode_id", reason));
        };
        check_frame(limits, &state.model.clone(), state, frame, objects, true)?;
        Some(state.progress)
    };
    let state = episodes
        .get_mut(task, &frame.episode_id)
        .expect("admitted episode");
    state.last_step = frame.step;
    state.last_seen = now;
    state.activity.observe(objects, flags);
    let at_rest = !state.activity.moving();
    let model = state.model.clone();
    if frame.end {
        episodes.remove(task, &frame.episode_id);
    }
    Ok((model, before, at_rest))
}
