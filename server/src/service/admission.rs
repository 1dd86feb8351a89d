//! Admitting a frame into its episode: the checks that need the model and the episode's
//! state (ids, scene, subtask, step order, the object-id budget), then the episode's
//! activity advances. State changes only when the frame is accepted.
use std::sync::Arc;
use std::time::Instant;

use gordon_core::scene::FieldError;
use gordon_core::ObjectBox;

use super::episodes::{EpisodeState, EpisodeStore, Eviction, Progress};
use super::registry::LoadedModel;
use super::request::{FrameRequest, Limits};

/// An accepted frame.
pub struct Admitted {
    /// The model that scores it: its episode's.
    pub model: Arc<LoadedModel>,
    /// Its episode's progress before the frame (None after a reset).
    pub before: Option<Progress>,
    /// No non-robot object moved since the episode's previous frame.
    pub at_rest: bool,
    /// The episode's motion as of this frame, for the rest gate
    /// ([`gordon_core::rest`]).
    pub motion: f32,
    /// The graph reads the admission's `filtered` objects, not the request's (the model's
    /// centre filter is on).
    pub filtered: bool,
}

/// Checks a frame against its model and its episode's state (ids, scene, subtask, step
/// order, the episode's object-id budget). `follows`: the frame must come after the
/// episode's last step.
pub fn check_frame(
    limits: &Limits,
    model: &LoadedModel,
    state: &EpisodeState,
    frame: &FrameRequest,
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
    check_id_budget(model, state, objects)
}

/// Tracks are allocated per object id: an episode may not grow them without bound.
fn check_id_budget(
    model: &LoadedModel,
    state: &EpisodeState,
    objects: &[ObjectBox],
) -> Result<(), FieldError> {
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

/// One batch's admission into the episode store (held locked by the caller).
pub struct Admission<'a> {
    pub episodes: &'a mut EpisodeStore,
    pub limits: &'a Limits,
    /// Reused activity flags.
    pub flags: &'a mut Vec<bool>,
    /// Reused objects of the last admitted frame as its graph reads them, when its model
    /// filters centres.
    pub filtered: &'a mut Vec<ObjectBox>,
    pub now: Instant,
}

impl Admission<'_> {
    /// Validates a frame of `task` (whose active model is `active`) against its episode
    /// and advances the episode's activity.
    pub fn admit(
        &mut self,
        task: &str,
        active: &Arc<LoadedModel>,
        frame: &FrameRequest,
        objects: &[ObjectBox],
    ) -> Result<Admitted, FieldError> {
        let before = if frame.reset {
            let fresh = EpisodeState::new(active.clone(), frame.step, self.now);
            check_frame(self.limits, active, &fresh, frame, objects, false)?;
            self.episodes.insert(task, &frame.episode_id, fresh);
            None
        } else {
            let Some(state) = self.episodes.get_mut(task, &frame.episode_id) else {
                return Err(self.unknown(task, &frame.episode_id));
            };
            check_frame(
                self.limits,
                &state.model.clone(),
                state,
                frame,
                objects,
                true,
            )?;
            Some(state.progress)
        };
        let state = self
            .episodes
            .get_mut(task, &frame.episode_id)
            .expect("admitted episode");
        state.last_step = frame.step;
        state.last_seen = self.now;
        state.activity.observe(objects, self.flags);
        let at_rest = !state.activity.moving();
        let motion = state.activity.motion();
        let filtered = state.activity.config().filters();
        if filtered {
            state.activity.filtered(objects, self.filtered);
        }
        let model = state.model.clone();
        if frame.end {
            self.episodes.remove(task, &frame.episode_id);
        }
        Ok(Admitted {
            model,
            before,
            at_rest,
            motion,
            filtered,
        })
    }

    /// The error for a continuing frame of an episode the store does not hold.
    fn unknown(&self, task: &str, episode_id: &str) -> FieldError {
        let limits = self.episodes.limits();
        let reason = match self.episodes.eviction(task, episode_id) {
            Some(Eviction::Idle) => format!(
                "episode '{episode_id}' was evicted after {} s idle; start it again with reset=true",
                limits.idle_ttl.as_secs_f64()
            ),
            Some(Eviction::Capacity) => format!(
                "episode '{episode_id}' was evicted: the server's episode limit ({} episodes, {} MiB) was reached; start it again with reset=true",
                limits.max_episodes,
                limits.max_bytes >> 20
            ),
            None => format!("unknown episode '{episode_id}': its first frame must set reset=true"),
        };
        FieldError::new("episode_id", reason)
    }
}

/// A bounded label for a refused frame: its field without indices (`objects[].center[]`).
pub fn error_reason(field: &str) -> &'static str {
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
