//! Per-episode state keyed by `(task, episode_id)`: the activity history, the last step,
//! the current subtask and the model version the episode started on.

use std::collections::HashMap;
use std::sync::Arc;

use gordon_core::EpisodeActivity;

use super::registry::LoadedModel;

#[derive(Debug)]
pub struct EpisodeState {
    pub activity: EpisodeActivity,
    pub last_step: u64,
    pub progress: Progress,
    /// The model this episode started on; it finishes on it.
    pub model: Arc<LoadedModel>,
}

/// Where an episode is in its task's subtasks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub subtask: u32,
    /// Consecutive frames the current subtask's classifier fired.
    pub streak: u32,
    /// The last subtask completed.
    pub done: bool,
}

/// Task → episode id → state (nested so lookups borrow `&str` keys).
#[derive(Debug, Default)]
pub struct EpisodeStore {
    tasks: HashMap<String, HashMap<String, EpisodeState>>,
}

impl EpisodeStore {
    pub fn get_mut(&mut self, task: &str, episode: &str) -> Option<&mut EpisodeState> {
        self.tasks.get_mut(task)?.get_mut(episode)
    }

    pub fn insert(&mut self, task: &str, episode: &str, state: EpisodeState) {
        let eps = match self.tasks.get_mut(task) {
            Some(e) => e,
            None => self.tasks.entry(task.to_string()).or_default(),
        };
        eps.insert(episode.to_string(), state);
    }

    pub fn remove(&mut self, task: &str, episode: &str) -> Option<EpisodeState> {
        self.tasks.get_mut(task)?.remove(episode)
    }

    pub fn len(&self) -> usize {
        self.tasks.values().map(HashMap::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
