//! The forward passes of a batch and the subtask progression over them.
//!
//! Frames of one episode in one batch depend on each other through progression, so scoring
//! is optimistic: every frame is scored with the subtask its episode is in when the batch
//! starts, then the frames after an advance are re-scored with the next subtask's model
//! (graph features do not depend on the model, so rows are reused). The final rewards are
//! exactly those of scoring the frames one by one.
use std::collections::HashMap;
use std::sync::Arc;

use gordon_core::progression::{advance, Advance, Rule};
use gordon_core::scene::GraphBatch;
use gordon_core::FrameScore;

use super::episodes::Progress;
use super::registry::LoadedModel;
use super::request::FrameRequest;

/// The graphs of one model's frames in a batch.
pub struct ModelBatch {
    pub model: Arc<LoadedModel>,
    pub graphs: GraphBatch,
}

impl AsRef<LoadedModel> for ModelBatch {
    fn as_ref(&self) -> &LoadedModel {
        &self.model
    }
}

/// An accepted frame waiting for its scores.
pub struct Pending<'a> {
    /// Index of its request in the batch.
    pub req: usize,
    /// Index of the frame in its request.
    pub frame: usize,
    /// Its request's task.
    pub task: &'a str,
    pub request: &'a FrameRequest,
    /// Its [`ModelBatch`] and row there.
    pub batch: usize,
    pub row: usize,
    /// Progress of its episode before this frame (a reset frame starts fresh).
    pub before: Option<Progress>,
    /// No non-robot object moved since the episode's previous frame.
    pub at_rest: bool,
}

/// A pending frame's outcome.
pub struct Scored {
    pub score: FrameScore,
    pub advance: Advance,
}

/// The fast path's buffers and a score buffer, grown once and reused: one set per batch in
/// flight (at most the number of scoring workers), whatever thread scores it.
#[derive(Default)]
pub struct Buffers {
    scratch: gordon_core::fast::Scratch,
    scores: Vec<FrameScore>,
}

type ScoreCache = HashMap<(usize, u32, usize), FrameScore>;

/// Scores every pending frame with its episode's current subtask, re-scoring after
/// advances until the assignment is consistent.
pub fn progress(buffers: &mut Buffers, batches: &[ModelBatch], pending: &[Pending]) -> Vec<Scored> {
    let mut assign: Vec<u32> = pending
        .iter()
        .map(|p| {
            p.before
                .unwrap_or_default()
                .pinned(p.request.subtask)
                .subtask
        })
        .collect();
    let mut cache = ScoreCache::new();
    loop {
        score_missing(buffers, batches, pending, &assign, &mut cache);
        let (out, changed) = walk(batches, pending, &mut assign, &cache);
        if !changed {
            return out;
        }
    }
}

/// One pass over the pending frames in order with the scores at hand: each episode's
/// progress frame by frame. Returns the outcomes and whether any frame's subtask differs
/// from the one it was scored with (`assign`, updated).
fn walk(
    batches: &[ModelBatch],
    pending: &[Pending],
    assign: &mut [u32],
    cache: &ScoreCache,
) -> (Vec<Scored>, bool) {
    let mut state: HashMap<(&str, &str), Progress> = HashMap::new();
    let mut out = Vec::with_capacity(pending.len());
    let mut changed = false;
    for (k, p) in pending.iter().enumerate() {
        let key = (p.task, p.request.episode_id.as_str());
        let s = match (p.request.reset, state.get(&key)) {
            (true, _) => Progress::default(),
            (false, Some(s)) => *s,
            (false, None) => p.before.unwrap_or_default(),
        }
        .pinned(p.request.subtask);
        if assign[k] != s.subtask {
            assign[k] = s.subtask;
            changed = true;
        }
        let Some(score) = cache.get(&(p.batch, s.subtask, p.row)).copied() else {
            out.push(Scored {
                score: FrameScore {
                    reward: 0.0,
                    distance: 0.0,
                    goal_prob: 0.0,
                    goal: false,
                    placed: false,
                    approach: 0.0,
                },
                advance: Advance {
                    subtask: s.subtask,
                    completed: false,
                    after: s,
                },
            });
            continue;
        };
        let m = &batches[p.batch].model;
        let rule = Rule::new(&m.manifest.progression, m.stages.len());
        let advance = advance(&rule, s, score.goal, p.at_rest);
        state.insert(key, advance.after);
        out.push(Scored { score, advance });
    }
    (out, changed)
}

/// Runs the forward passes still missing for the current assignment: per (batch, stage),
/// one pass over just the rows that need it, on the fast CPU path.
fn score_missing(
    buffers: &mut Buffers,
    batches: &[ModelBatch],
    pending: &[Pending],
    assign: &[u32],
    cache: &mut ScoreCache,
) {
    let mut need: HashMap<(usize, u32), Vec<usize>> = HashMap::new();
    for (p, &s) in pending.iter().zip(assign) {
        if !cache.contains_key(&(p.batch, s, p.row)) {
            need.entry((p.batch, s)).or_default().push(p.row);
        }
    }
    let mut keys: Vec<_> = need.keys().copied().collect();
    keys.sort_unstable();
    let Buffers { scratch, scores } = buffers;
    for key @ (b, s) in keys {
        let rows = &need[&key];
        let ModelBatch { model: m, graphs } = &batches[b];
        let stage = &m.stages[s as usize];
        if rows.len() == graphs.len {
            stage.score_fast(graphs, scratch, scores);
        } else {
            let mut sub = GraphBatch::new(&m.model.scene);
            for &r in rows {
                sub.extend_from(graphs, r);
            }
            stage.score_fast(&sub, scratch, scores);
        }
        for (&r, sc) in rows.iter().zip(scores.iter()) {
            cache.insert((b, s, r), *sc);
        }
    }
}
