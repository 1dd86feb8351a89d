//! Scores batches of requests in three steps: admit each frame into its episode (checks,
//! activity, in arrival order), run one forward pass per (model, stage) over every request
//! in the batch with subtask progression ([`super::forward`]), then respond. A bad frame
//! gets an error naming the field and never touches its episode's state or its
//! neighbours.
//!
//! Progression (the rule is [`gordon_core::progression`]): a frame gets the reward of its
//! episode's current subtask; when that subtask's classifier has fired `hold_frames`
//! consecutive frames, with the scene at rest, the episode advances.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use gordon_core::scene::{clip, FieldError};
use gordon_core::ObjectBox;

use super::admission::{check_frame, error_reason, Admission, Admitted};
use super::episodes::{EpisodeLimits, EpisodeState, EpisodeStore, Progress};
use super::error::ServiceError;
use super::forward::{self, Buffers, ModelBatch, Pending, Scored};
use super::metrics::Metrics;
use super::registry::{LoadedModel, ModelRegistry};
pub use super::request::Limits;
use super::request::{EpisodeResume, FrameRequest, ResumeJob, ScoreJob};
use crate::proto;

/// A batch after admission: the responses so far, the accepted frames and their graphs.
struct AdmittedBatch<'a> {
    out: Vec<Result<proto::ScoreResponse, ServiceError>>,
    models: Vec<ModelBatch>,
    pending: Vec<Pending<'a>>,
    /// (task, reason) of each refused frame, for the metrics.
    refused: Vec<(&'a str, &'static str)>,
}

impl<'a> AdmittedBatch<'a> {
    fn new(requests: usize) -> Self {
        Self {
            out: Vec::with_capacity(requests),
            models: Vec::new(),
            pending: Vec::new(),
            refused: Vec::new(),
        }
    }

    /// Adds an accepted frame's graph to its model's batch.
    /// `flags`: the activity flags its admission left.
    /// `objects`: the frame's objects as its graph reads them.
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        req: usize,
        frame: usize,
        task: &'a str,
        f: &'a FrameRequest,
        a: Admitted,
        objects: &[ObjectBox],
        flags: &[bool],
    ) {
        let b = match self
            .models
            .iter()
            .position(|m| Arc::ptr_eq(&m.model, &a.model))
        {
            Some(b) => b,
            None => {
                let graphs = gordon_core::scene::GraphBatch::new(&a.model.model.scene);
                self.models.push(ModelBatch {
                    model: a.model.clone(),
                    graphs,
                });
                self.models.len() - 1
            }
        };
        let ModelBatch { model: m, graphs } = &mut self.models[b];
        graphs.push_in_episode(
            &m.model.scene,
            objects,
            flags,
            m.model.activity.alpha,
            a.motion,
        );
        self.pending.push(Pending {
            req,
            frame,
            task,
            request: f,
            batch: b,
            row: graphs.len - 1,
            before: a.before,
            at_rest: a.at_rest,
        });
    }

    fn refuse(&mut self, req: usize, frame: usize, task: &'a str, e: FieldError) {
        self.refused.push((task, error_reason(&e.field)));
        if let Ok(resp) = &mut self.out[req] {
            resp.results[frame].error = Some(proto::FrameError {
                field: e.field,
                reason: e.reason,
            });
        }
    }
}

/// A scored frame's result; never a NaN for an RL learner: a non-finite score refuses the
/// frame instead.
fn frame_result(m: &LoadedModel, s: &Scored) -> Result<proto::FrameResult, proto::FrameError> {
    let score = &s.score;
    if !(score.reward.is_finite() && score.distance.is_finite() && score.goal_prob.is_finite()) {
        return Err(proto::FrameError {
            field: "objects".into(),
            reason: "the model produced a non-finite score for this scene".into(),
        });
    }
    Ok(proto::FrameResult {
        reward: score.reward,
        distance: score.distance,
        goal_prob: score.goal_prob,
        goal: score.goal,
        subtask: s.advance.subtask,
        subtask_done: s.advance.completed,
        task_done: s.advance.after.done,
        version: m.version_bytes.clone(),
        model_hash: m.hash_bytes.clone(),
        error: None,
        goal_streak: s.advance.after.streak,
    })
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
    pub fn check(&self, req: &ScoreJob) -> Result<Arc<LoadedModel>, ServiceError> {
        let model = self.model(&req.task)?;
        if req.is_empty() {
            return Err(ServiceError::InvalidArgument {
                field: "frames",
                reason: "no frames".into(),
            });
        }
        if req.len() > self.limits.max_frames {
            return Err(ServiceError::InvalidArgument {
                field: "frames",
                reason: format!(
                    "{} frames, at most {} per request",
                    req.len(),
                    self.limits.max_frames
                ),
            });
        }
        Ok(model)
    }

    /// Scores one request on its own (blocking).
    pub fn score(&self, job: &ScoreJob) -> Result<proto::ScoreResponse, ServiceError> {
        self.score_batch(&[job])
            .pop()
            .expect("one result per request")
    }

    /// Scores several requests as one batch, in order (blocking: run it off the reactor).
    /// The result is the same as scoring them one after the other: admit every frame into
    /// its episode, run the forward passes with subtask progression, then answer.
    pub fn score_batch(
        &self,
        jobs: &[&ScoreJob],
    ) -> Vec<Result<proto::ScoreResponse, ServiceError>> {
        let Ok(mut batch) = self.admit(jobs) else {
            return jobs
                .iter()
                .map(|_| Err(ServiceError::Internal("episode store poisoned".into())))
                .collect();
        };
        let mut buffers = self
            .buffers
            .lock()
            .ok()
            .and_then(|mut b| b.pop())
            .unwrap_or_default();
        let scored = forward::progress(&mut buffers, &batch.models, &batch.pending);
        if let Ok(mut b) = self.buffers.lock() {
            b.push(buffers);
        }
        self.respond(&mut batch, &scored);
        batch.out
    }

    /// Request-level checks, then each frame into its episode (under the store's lock) and
    /// its graph into its model's batch. Refused frames get their error in place.
    fn admit<'a>(&self, jobs: &[&'a ScoreJob]) -> Result<AdmittedBatch<'a>, ServiceError> {
        let mut batch = AdmittedBatch::new(jobs.len());
        let actives: Vec<Option<Arc<LoadedModel>>> = jobs
            .iter()
            .map(|job| match self.check(job) {
                Ok(m) => {
                    batch.out.push(Ok(proto::ScoreResponse {
                        sequence: job.sequence,
                        results: vec![proto::FrameResult::default(); job.len()],
                    }));
                    Some(m)
                }
                Err(e) => {
                    batch.out.push(Err(e));
                    None
                }
            })
            .collect();
        let (mut flags, mut filtered) = (Vec::new(), Vec::new());
        let mut episodes = self.lock()?;
        let mut admission = Admission {
            episodes: &mut episodes,
            limits: &self.limits,
            flags: &mut flags,
            filtered: &mut filtered,
            now: Instant::now(),
        };
        for (r, job) in jobs.iter().enumerate() {
            let Some(active) = &actives[r] else { continue };
            for (i, frame) in job.frames().iter().enumerate() {
                let admitted = frame.as_ref().map_err(Clone::clone).and_then(|f| {
                    let a = admission.admit(&job.task, active, f, job.objects(f))?;
                    Ok((f, a))
                });
                match admitted {
                    Ok((f, a)) => {
                        let objects = if a.filtered {
                            admission.filtered.as_slice()
                        } else {
                            job.objects(f)
                        };
                        batch.push(r, i, &job.task, f, a, objects, admission.flags)
                    }
                    Err(e) => batch.refuse(r, i, &job.task, e),
                }
            }
        }
        Ok(batch)
    }

    /// Fills in the scored frames' results, leaves each episode's progress behind and
    /// counts frames, rewards and refusals.
    fn respond(&self, batch: &mut AdmittedBatch<'_>, scored: &[Scored]) {
        if let Ok(mut episodes) = self.lock() {
            for (p, s) in batch.pending.iter().zip(scored) {
                let m = &batch.models[p.batch].model;
                if let Ok(resp) = &mut batch.out[p.req] {
                    match frame_result(m, s) {
                        Ok(r) => resp.results[p.frame] = r,
                        Err(e) => {
                            resp.results[p.frame].error = Some(e);
                            continue;
                        }
                    }
                }
                // The last frame of each episode in the batch leaves its progress behind
                // (ended episodes are already gone).
                if let Some(state) = episodes.get_mut(p.task, &p.request.episode_id) {
                    if Arc::ptr_eq(&state.model, m) {
                        state.progress = s.advance.after;
                    }
                }
            }
            self.metrics.episodes_changed(&mut episodes);
        }
        self.metrics.record_frames(
            &batch.models,
            batch
                .pending
                .iter()
                .map(|p| p.batch)
                .zip(scored.iter().map(|s| s.score.reward)),
        );
        for &(task, reason) in &batch.refused {
            self.metrics.frame_error(task, reason);
        }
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
    pub fn end_episodes(&self, task: &str, episode_ids: &[String]) -> Result<u32, ServiceError> {
        self.model(task)?;
        let mut e = self.lock()?;
        let n = episode_ids
            .iter()
            .filter(|id| e.remove(task, id).is_some())
            .count();
        self.metrics.episodes_changed(&mut e);
        Ok(n as u32)
    }

    /// The limits requests are checked against (at the edge, too).
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Rebuilds episodes from their frames since reset and their last progress (after a
    /// client reconnects, e.g. to a restarted server). Per episode: None when resumed.
    pub fn resume(&self, req: &ResumeJob) -> Result<Vec<Option<proto::FrameError>>, ServiceError> {
        self.model(&req.task)?;
        let snapshot = self.registry.snapshot();
        let mut flags = Vec::new();
        let now = Instant::now();
        let mut e = self.lock()?;
        let out = req
            .episodes
            .iter()
            .enumerate()
            .map(|(k, ep)| {
                let Some(model) = snapshot.version(&req.task, &ep.version) else {
                    return Some(resume_error(
                        k,
                        "version",
                        format!("{} version '{}' is not loaded", req.task, ep.version),
                    ));
                };
                match self.rebuild(&req.task, k, model, ep, &mut flags, now) {
                    Ok(state) => {
                        e.insert(&req.task, &ep.episode_id, state);
                        None
                    }
                    Err(fe) => Some(fe),
                }
            })
            .collect();
        self.metrics.episodes_changed(&mut e);
        Ok(out)
    }

    /// The `k`th resumed episode's state, checked against `model` (its version's).
    fn rebuild(
        &self,
        task: &str,
        k: usize,
        model: &Arc<LoadedModel>,
        ep: &EpisodeResume,
        flags: &mut Vec<bool>,
        now: Instant,
    ) -> Result<EpisodeState, proto::FrameError> {
        if model.hash != ep.model_hash {
            return Err(resume_error(
                k,
                "model_hash",
                format!(
                    "{task} version {} has hash {}, not {}",
                    ep.version, model.hash, ep.model_hash
                ),
            ));
        }
        if ep.episode_id.is_empty() || ep.episode_id.len() > self.limits.max_id_bytes {
            return Err(resume_error(
                k,
                "episode_id",
                format!("must be 1..={} bytes", self.limits.max_id_bytes),
            ));
        }
        let frames = ep.frames();
        if frames.is_empty() || !frames[0].reset {
            return Err(resume_error(
                k,
                "frames",
                "the frames since the episode's reset, the first with reset=true".into(),
            ));
        }
        if ep.subtask as usize >= model.stages.len() {
            return Err(resume_error(
                k,
                "subtask",
                format!(
                    "subtask {} out of range (task has {})",
                    ep.subtask,
                    model.stages.len()
                ),
            ));
        }
        let mut state = EpisodeState::new(model.clone(), frames[0].step, now);
        for (j, frame) in frames.iter().enumerate() {
            let objects = ep.objects(frame);
            if let Err(fe) = check_frame(&self.limits, model, &state, frame, objects, j > 0) {
                return Err(resume_error(
                    k,
                    &format!("frames[{j}].{}", fe.field),
                    fe.reason,
                ));
            }
            state.last_step = frame.step;
            state.activity.observe(objects, flags);
        }
        state.progress = Progress {
            subtask: ep.subtask,
            streak: ep.goal_streak,
            done: ep.task_done,
        };
        Ok(state)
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

/// A resumed episode's refusal: `field` of its `k`th episode.
fn resume_error(k: usize, field: &str, reason: String) -> proto::FrameError {
    proto::FrameError {
        field: format!("episodes[{k}].{field}"),
        reason,
    }
}
