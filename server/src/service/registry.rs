//! Loaded models by task. At start every bundle under `models/<task>/<version>/` is
//! loaded and verified; a bundle that fails is refused with a log line and the others
//! serve. The highest valid version of each task is active.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use gordon_core::{Bundle, Manifest, RewardModel};

/// A verified bundle ready to score.
#[derive(Debug)]
pub struct LoadedModel {
    pub task: String,
    pub version: String,
    pub hash: String,
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// The full-task model (graph spec and activity settings are shared by every stage).
    pub model: RewardModel,
    /// Stage models in progression order: the subtasks, or the full-task model alone.
    pub stages: Vec<RewardModel>,
}

impl From<Bundle> for LoadedModel {
    fn from(b: Bundle) -> Self {
        let stages = if b.subtasks.is_empty() { vec![b.model.clone()] } else { b.subtasks };
        Self { task: b.manifest.task.clone(), version: b.manifest.version.clone(), hash: b.hash, dir: b.dir, model: b.model, manifest: b.manifest, stages }
    }
}

impl LoadedModel {
    pub fn hold_frames(&self) -> u32 {
        self.manifest.progression.hold_frames.max(1)
    }
}

#[derive(Debug, Default)]
pub struct ModelRegistry {
    active: BTreeMap<String, Arc<LoadedModel>>,
}

/// What loading a models directory did, for logs and tests.
#[derive(Debug, Default)]
pub struct LoadReport {
    pub loaded: Vec<(String, String)>,
    pub refused: Vec<(PathBuf, String)>,
}

fn version_key(v: &str) -> (u64, String) {
    (v.parse().unwrap_or(0), v.to_string())
}

impl ModelRegistry {
    /// Loads every `<task>/<version>/manifest.json` under `root`.
    pub fn load_dir(root: &Path) -> (Self, LoadReport) {
        let device = gordon_core::device::inference();
        let mut report = LoadReport::default();
        let mut reg = Self::default();
        let mut dirs: Vec<PathBuf> = Vec::new();
        for task in read_dirs(root) {
            dirs.extend(read_dirs(&task).into_iter().filter(|v| v.join(gordon_core::bundle::MANIFEST).is_file()));
        }
        dirs.sort();
        for dir in dirs {
            match Bundle::load(&dir, &device) {
                Ok(b) => {
                    let dir_task = dir.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned());
                    if dir_task.as_deref() != Some(b.manifest.task.as_str()) {
                        tracing::warn!(dir = %dir.display(), task = %b.manifest.task, "bundle's task differs from its directory name; serving it under its manifest task");
                    }
                    tracing::info!(task = %b.manifest.task, version = %b.manifest.version, hash = %b.hash, dir = %dir.display(), "loaded model");
                    report.loaded.push((b.manifest.task.clone(), b.manifest.version.clone()));
                    let m = Arc::new(LoadedModel::from(b));
                    let replace = reg.active.get(&m.task).is_none_or(|cur| version_key(&m.version) > version_key(&cur.version));
                    if replace {
                        reg.active.insert(m.task.clone(), m);
                    }
                }
                Err(e) => {
                    tracing::error!(dir = %dir.display(), error = %e, "refused bundle");
                    report.refused.push((dir, e.to_string()));
                }
            }
        }
        (reg, report)
    }

    pub fn get(&self, task: &str) -> Option<&Arc<LoadedModel>> {
        self.active.get(task)
    }

    pub fn tasks(&self) -> Vec<String> {
        self.active.keys().cloned().collect()
    }

    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    pub fn insert(&mut self, m: LoadedModel) {
        self.active.insert(m.task.clone(), Arc::new(m));
    }
}

fn read_dirs(p: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(p)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')))
        .collect();
    v.sort();
    v
}
