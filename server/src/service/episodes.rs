//! Per-episode state keyed by `(task, episode_id)`: the activity history, the last step,
//! the current subtask and the model version the episode started on.
//!
//! The store is bounded: an idle TTL, a maximum count and a memory budget (each episode
//! is charged a fixed size: its ring buffers are sized by the model once). When full, the
//! least recently used episode is evicted. Evictions leave a tombstone so the episode's
//! next frame is told why it is gone, instead of silently restarting its history.

use std::collections::HashMap;
use std::num::NonZeroUsize;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gordon_core::EpisodeActivity;
use lru::LruCache;

use super::registry::LoadedModel;

#[derive(Debug)]
pub struct EpisodeState {
    pub activity: EpisodeActivity,
    pub last_step: u64,
    pub progress: Progress,
    /// The model this episode started on; it finishes on it.
    pub model: Arc<LoadedModel>,
    pub last_seen: Instant,
    /// Bytes charged against the memory budget.
    pub bytes: usize,
}

impl EpisodeState {
    pub fn new(model: Arc<LoadedModel>, last_step: u64, now: Instant) -> Self {
        let bytes = episode_bytes(&model);
        let activity =
            EpisodeActivity::with_capacity(model.model.activity, model.model.scene.max_objects);
        Self {
            activity,
            last_step,
            progress: Progress::default(),
            model,
            last_seen: now,
            bytes,
        }
    }
}

/// Fixed per-episode charge: one ring of centres per object slot plus map and
/// id overhead, for the model's largest scene, and the rest gate's previous frame.
pub fn episode_bytes(model: &LoadedModel) -> usize {
    let per_object = model.model.activity.ring_len() * 12 + 128;
    // Up to two tracks per object slot (see the id budget in scoring) and a 256-byte id.
    let tracks = 2 * model.model.scene.max_objects * per_object;
    // The rest gate keeps each node's last centre and id (`gordon_core::rest`).
    let previous = model.model.scene.max_objects * (12 + 24 + 256);
    768 + tracks + previous
}

/// Where an episode is in its task's subtasks (the rule is core's).
pub use gordon_core::progression::Progress;

#[derive(Debug, Clone)]
pub struct EpisodeLimits {
    pub max_episodes: usize,
    pub max_bytes: usize,
    pub idle_ttl: Duration,
}

impl Default for EpisodeLimits {
    fn default() -> Self {
        Self {
            max_episodes: 100_000,
            max_bytes: 1 << 30,
            idle_ttl: Duration::from_secs(600),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eviction {
    Idle,
    Capacity,
}

impl Eviction {
    pub fn as_str(self) -> &'static str {
        match self {
            Eviction::Idle => "idle",
            Eviction::Capacity => "capacity",
        }
    }
}

/// Task → episode id → state (nested so lookups borrow `&str` keys).
pub struct EpisodeStore {
    tasks: HashMap<String, LruCache<String, EpisodeState>>,
    tombstones: HashMap<String, LruCache<String, Eviction>>,
    len: usize,
    bytes: usize,
    limits: EpisodeLimits,
    tombstone_cap: NonZeroUsize,
    /// Evictions since the last [`EpisodeStore::take_evictions`], by reason.
    evicted: [u64; 2],
}

impl Default for EpisodeStore {
    fn default() -> Self {
        Self::new(EpisodeLimits::default())
    }
}

impl EpisodeStore {
    pub fn new(limits: EpisodeLimits) -> Self {
        let tombstone_cap =
            NonZeroUsize::new(limits.max_episodes.clamp(1024, 1 << 20)).expect("non-zero");
        Self {
            tasks: HashMap::new(),
            tombstones: HashMap::new(),
            len: 0,
            bytes: 0,
            limits,
            tombstone_cap,
            evicted: [0; 2],
        }
    }

    pub fn limits(&self) -> &EpisodeLimits {
        &self.limits
    }

    /// The episode's state, marked as most recently used.
    pub fn get_mut(&mut self, task: &str, episode: &str) -> Option<&mut EpisodeState> {
        self.tasks.get_mut(task)?.get_mut(episode)
    }

    /// Why an unknown episode is gone, if it was evicted.
    pub fn eviction(&self, task: &str, episode: &str) -> Option<Eviction> {
        self.tombstones.get(task)?.peek(episode).copied()
    }

    /// Inserts (or replaces) an episode, evicting least recently used ones to stay within
    /// the count and memory limits.
    pub fn insert(&mut self, task: &str, episode: &str, state: EpisodeState) {
        self.remove(task, episode);
        if let Some(t) = self.tombstones.get_mut(task) {
            t.pop(episode);
        }
        while self.len > 0
            && (self.len + 1 > self.limits.max_episodes
                || self.bytes + state.bytes > self.limits.max_bytes)
        {
            self.evict_oldest(Eviction::Capacity);
        }
        self.len += 1;
        self.bytes += state.bytes;
        let eps = match self.tasks.get_mut(task) {
            Some(e) => e,
            None => self
                .tasks
                .entry(task.to_string())
                .or_insert_with(LruCache::unbounded),
        };
        eps.put(episode.to_string(), state);
    }

    pub fn remove(&mut self, task: &str, episode: &str) -> Option<EpisodeState> {
        let s = self.tasks.get_mut(task)?.pop(episode)?;
        self.len -= 1;
        self.bytes -= s.bytes;
        Some(s)
    }

    fn evict_oldest(&mut self, why: Eviction) {
        let oldest = self
            .tasks
            .iter()
            .filter_map(|(t, eps)| eps.peek_lru().map(|(_, s)| (s.last_seen, t.clone())))
            .min();
        if let Some((_, task)) = oldest {
            self.evict_lru_of(&task, why);
        }
    }

    fn evict_lru_of(&mut self, task: &str, why: Eviction) {
        let Some((id, s)) = self.tasks.get_mut(task).and_then(LruCache::pop_lru) else {
            return;
        };
        self.len -= 1;
        self.bytes -= s.bytes;
        self.evicted[why as usize] += 1;
        tracing::debug!(task, episode = %id, reason = why.as_str(), "evicted episode");
        let cap = self.tombstone_cap;
        match self.tombstones.get_mut(task) {
            Some(t) => t.put(id, why),
            None => self
                .tombstones
                .entry(task.to_string())
                .or_insert_with(|| LruCache::new(cap))
                .put(id, why),
        };
    }

    /// Evicts every episode idle for longer than the TTL.
    pub fn sweep(&mut self, now: Instant) {
        let ttl = self.limits.idle_ttl;
        let tasks: Vec<String> = self.tasks.keys().cloned().collect();
        for task in tasks {
            while self
                .tasks
                .get(&task)
                .and_then(|e| e.peek_lru())
                .is_some_and(|(_, s)| now.saturating_duration_since(s.last_seen) > ttl)
            {
                self.evict_lru_of(&task, Eviction::Idle);
            }
        }
    }

    /// Evictions by reason (idle, capacity) since the last call.
    pub fn take_evictions(&mut self) -> [u64; 2] {
        std::mem::take(&mut self.evicted)
    }

    /// Live episodes pinned to each model (by pointer).
    pub fn count_by_model(&self) -> Vec<(Arc<LoadedModel>, usize)> {
        let mut out: Vec<(Arc<LoadedModel>, usize)> = Vec::new();
        for s in self.tasks.values().flat_map(|e| e.iter().map(|(_, s)| s)) {
            match out.iter_mut().find(|(m, _)| Arc::ptr_eq(m, &s.model)) {
                Some((_, n)) => *n += 1,
                None => out.push((s.model.clone(), 1)),
            }
        }
        out
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn bytes(&self) -> usize {
        self.bytes
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}
