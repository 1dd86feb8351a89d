//! Loaded models by task and version. Every version of a task stays resident until it is
//! unloaded; one of them is active (new episodes start on it). Readers take a snapshot
//! (`arc-swap`), so activation is atomic and never blocks scoring; admin changes are
//! serialised and build a new snapshot.
//!
//! At start every bundle under `<root>/<task>/<version>/` is loaded and verified; a
//! bundle that fails is refused with a log line and the others serve. The highest valid
//! version of each task is active.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use arc_swap::ArcSwap;
use gordon_core::{Bundle, Manifest, RewardModel};

/// A verified bundle ready to score.
#[derive(Debug)]
pub struct LoadedModel {
    pub task: String,
    pub version: String,
    pub hash: String,
    pub dir: PathBuf,
    /// The bundle directory relative to the models root.
    pub path: String,
    /// `version` and `hash` as shared bytes for results (cloned per frame without allocating).
    pub version_bytes: bytes::Bytes,
    pub hash_bytes: bytes::Bytes,
    pub manifest: Manifest,
    /// The full-task model (graph spec and activity settings are shared by every stage).
    pub model: RewardModel,
    /// Stage models in progression order: the subtasks, or the full-task model alone.
    pub stages: Vec<RewardModel>,
}

impl LoadedModel {
    fn new(b: Bundle, path: String) -> Self {
        let stages = if b.subtasks.is_empty() {
            vec![b.model.clone()]
        } else {
            b.subtasks
        };
        let (version_bytes, hash_bytes) = (
            bytes::Bytes::from(b.manifest.version.clone()),
            bytes::Bytes::from(b.hash.clone()),
        );
        Self {
            task: b.manifest.task.clone(),
            version: b.manifest.version.clone(),
            hash: b.hash,
            dir: b.dir,
            path,
            version_bytes,
            hash_bytes,
            model: b.model,
            manifest: b.manifest,
            stages,
        }
    }

    pub fn hold_frames(&self) -> u32 {
        self.manifest.progression.hold_frames.max(1)
    }
}

/// The versions of one task.
#[derive(Debug, Clone, Default)]
pub struct TaskModels {
    pub versions: BTreeMap<String, Arc<LoadedModel>>,
    pub active: Option<String>,
    /// Versions active before the current one, most recent last (for rollback).
    history: Vec<String>,
}

impl TaskModels {
    pub fn active(&self) -> Option<&Arc<LoadedModel>> {
        self.active.as_ref().and_then(|v| self.versions.get(v))
    }
}

/// An immutable view of every task's models.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    pub tasks: BTreeMap<String, TaskModels>,
}

impl Snapshot {
    pub fn active(&self, task: &str) -> Option<&Arc<LoadedModel>> {
        self.tasks.get(task)?.active()
    }

    pub fn tasks(&self) -> Vec<String> {
        self.tasks
            .iter()
            .filter(|(_, t)| t.active.is_some())
            .map(|(k, _)| k.clone())
            .collect()
    }

    pub fn version(&self, task: &str, version: &str) -> Option<&Arc<LoadedModel>> {
        self.tasks.get(task)?.versions.get(version)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("path: {0}")]
    PathRefused(String),
    #[error("path: {0}")]
    NotFound(String),
    #[error("{0}")]
    UnknownModel(String),
    #[error("bundle refused: {0}")]
    Invalid(String),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Precondition(String),
}

/// What loading the models root did at start, for logs and tests.
#[derive(Debug, Default)]
pub struct LoadReport {
    pub loaded: Vec<(String, String)>,
    pub refused: Vec<(PathBuf, String)>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapOp {
    Load,
    Activate,
    Rollback,
    Unload,
}

impl SwapOp {
    pub fn as_str(self) -> &'static str {
        match self {
            SwapOp::Load => "load",
            SwapOp::Activate => "activate",
            SwapOp::Rollback => "rollback",
            SwapOp::Unload => "unload",
        }
    }
}

pub struct ModelRegistry {
    root: PathBuf,
    snapshot: ArcSwap<Snapshot>,
    /// Serialises admin changes (readers never take it).
    write: Mutex<()>,
    /// False until the models root has been loaded at start.
    ready: AtomicBool,
}

fn version_key(v: &str) -> (u64, String) {
    (v.parse().unwrap_or(0), v.to_string())
}

impl ModelRegistry {
    /// An empty registry over `root` (canonicalised when it exists); not ready until
    /// [`ModelRegistry::load_root`] ran.
    pub fn new(root: &Path) -> Self {
        let root = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
        Self {
            root,
            snapshot: ArcSwap::from_pointee(Snapshot::default()),
            write: Mutex::new(()),
            ready: AtomicBool::new(false),
        }
    }

    /// A ready registry holding the given models (tests and benchmarks).
    pub fn from_models(root: &Path, models: Vec<LoadedModel>) -> Self {
        let reg = Self::new(root);
        let mut snap = Snapshot::default();
        for m in models {
            let t = snap.tasks.entry(m.task.clone()).or_default();
            t.active = Some(m.version.clone());
            t.versions.insert(m.version.clone(), Arc::new(m));
        }
        reg.snapshot.store(Arc::new(snap));
        reg.ready.store(true, Ordering::Release);
        reg
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn snapshot(&self) -> arc_swap::Guard<Arc<Snapshot>> {
        self.snapshot.load()
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    pub fn active(&self, task: &str) -> Option<Arc<LoadedModel>> {
        self.snapshot.load().active(task).cloned()
    }

    pub fn tasks(&self) -> Vec<String> {
        self.snapshot.load().tasks()
    }

    pub fn is_empty(&self) -> bool {
        self.snapshot
            .load()
            .tasks
            .values()
            .all(|t| t.active.is_none())
    }

    /// Loads every `<task>/<version>/manifest.json` under the root and marks the
    /// registry ready.
    pub fn load_root(&self) -> LoadReport {
        let mut report = LoadReport::default();
        let mut dirs: Vec<PathBuf> = Vec::new();
        for task in read_dirs(&self.root) {
            dirs.extend(
                read_dirs(&task)
                    .into_iter()
                    .filter(|v| v.join(gordon_core::bundle::MANIFEST).is_file()),
            );
        }
        dirs.sort();
        let loaded = self.update(|snap| {
            for dir in dirs {
                match self.load_bundle(&dir, self.relative(&dir)) {
                    Ok(m) => {
                        let t = snap.tasks.entry(m.task.clone()).or_default();
                        if let Some(cur) = t.versions.get(&m.version) {
                            // Only possible when a task directory holds another task's bundle.
                            let e = RegistryError::Conflict(format!(
                                "{} version {} is already loaded from {} (hash {}); refused the second bundle claiming it (hash {})",
                                m.task, m.version, cur.path, cur.hash, m.hash
                            ));
                            tracing::error!(dir = %dir.display(), error = %e, "refused bundle");
                            report.refused.push((dir, e.to_string()));
                            continue;
                        }
                        report.loaded.push((m.task.clone(), m.version.clone()));
                        let replace = t
                            .active()
                            .is_none_or(|cur| version_key(&m.version) > version_key(&cur.version));
                        if replace {
                            t.active = Some(m.version.clone());
                        }
                        t.versions.insert(m.version.clone(), Arc::new(m));
                    }
                    Err(e) => {
                        tracing::error!(dir = %dir.display(), error = %e, "refused bundle");
                        report.refused.push((dir, e.to_string()));
                    }
                }
            }
            Ok(())
        });
        debug_assert!(
            loaded.is_ok(),
            "loading the root refuses bundles one by one"
        );
        self.ready.store(true, Ordering::Release);
        report
    }

    /// A bundle directory as shown to admins: relative to the models root.
    fn relative(&self, dir: &Path) -> String {
        dir.strip_prefix(&self.root)
            .unwrap_or(dir)
            .to_string_lossy()
            .into_owned()
    }

    fn load_bundle(&self, dir: &Path, rel: String) -> Result<LoadedModel, RegistryError> {
        let device = gordon_core::device::inference();
        let b = Bundle::load(dir, &device)
            .map_err(|e| RegistryError::Invalid(format!("{}: {e}", dir.display())))?;
        let dir_task = dir
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned());
        // `<task>/<version>/` is the layout: a copy of version 1 under `T/2` would
        // otherwise serve silently as a second "version 1".
        let dir_version = dir.file_name().map(|n| n.to_string_lossy().into_owned());
        if dir_version.as_deref() != Some(b.manifest.version.as_str()) {
            return Err(RegistryError::Invalid(format!(
                "{}: its manifest says version '{}' but the directory is '{}'; a bundle lives in <task>/<version>/",
                dir.display(),
                b.manifest.version,
                dir_version.unwrap_or_default()
            )));
        }
        if dir_task.as_deref() != Some(b.manifest.task.as_str()) {
            tracing::warn!(dir = %dir.display(), task = %b.manifest.task, "bundle's task differs from its directory name; serving it under its manifest task");
        }
        tracing::info!(task = %b.manifest.task, version = %b.manifest.version, hash = %b.hash, dir = %dir.display(), "loaded model");
        Ok(LoadedModel::new(b, rel))
    }

    /// Resolves an admin-supplied path strictly inside the models root: relative, no
    /// `.`/`..` components, and (after following symlinks) still under the root.
    pub fn resolve(&self, path: &str) -> Result<PathBuf, RegistryError> {
        if path.is_empty() {
            return Err(RegistryError::PathRefused("empty path".into()));
        }
        let p = Path::new(path);
        if p.is_absolute() || p.has_root() {
            return Err(RegistryError::PathRefused(format!(
                "'{path}' is absolute; give a path relative to the models root"
            )));
        }
        // Raw segments too: `Path::components` drops interior `.`.
        if p.components().any(|c| !matches!(c, Component::Normal(_)))
            || path.split(['/', '\\']).any(|seg| seg == "." || seg == "..")
        {
            return Err(RegistryError::PathRefused(format!(
                "'{path}' has '.' or '..' components; they are refused"
            )));
        }
        let joined = self.root.join(p);
        let canon = joined
            .canonicalize()
            .map_err(|e| RegistryError::NotFound(format!("'{path}' under the models root: {e}")))?;
        if !canon.starts_with(&self.root) {
            return Err(RegistryError::PathRefused(format!(
                "'{path}' resolves outside the models root (symlink to {})",
                canon.display()
            )));
        }
        if !canon.join(gordon_core::bundle::MANIFEST).is_file() {
            return Err(RegistryError::NotFound(format!(
                "'{path}' has no {}",
                gordon_core::bundle::MANIFEST
            )));
        }
        Ok(canon)
    }

    /// Loads (and verifies) a bundle; optionally activates it. A failure changes nothing.
    /// Loading the same bundle twice is a no-op; another bundle under a loaded
    /// task/version is a conflict.
    pub fn load(&self, path: &str, activate: bool) -> Result<Arc<LoadedModel>, RegistryError> {
        let dir = self.resolve(path)?;
        // Verification and the smoke pass run before the write lock: scoring and other
        // admin reads go on meanwhile.
        let m = self.load_bundle(&dir, self.relative(&dir))?;
        self.update(|snap| {
            let t = snap.tasks.entry(m.task.clone()).or_default();
            let m = match t.versions.get(&m.version) {
                Some(cur) if cur.hash == m.hash => cur.clone(),
                Some(cur) => {
                    return Err(RegistryError::Conflict(format!(
                        "{} version {} is already loaded with hash {} (this bundle: {}); unload it first",
                        m.task, m.version, cur.hash, m.hash
                    )))
                }
                None => {
                    let m = Arc::new(m);
                    t.versions.insert(m.version.clone(), m.clone());
                    m
                }
            };
            if activate || t.active.is_none() {
                set_active(t, &m.version);
            }
            Ok(m)
        })
    }

    pub fn activate(&self, task: &str, version: &str) -> Result<Arc<LoadedModel>, RegistryError> {
        self.update(|snap| {
            let t = task_mut(snap, task)?;
            let m = t.versions.get(version).cloned().ok_or_else(|| {
                RegistryError::UnknownModel(format!("{task} version {version} is not loaded"))
            })?;
            set_active(t, version);
            Ok(m)
        })
    }

    pub fn rollback(&self, task: &str) -> Result<Arc<LoadedModel>, RegistryError> {
        self.update(|snap| {
            let t = task_mut(snap, task)?;
            // Skip history entries unloaded since.
            while let Some(prev) = t.history.pop() {
                if let Some(m) = t.versions.get(&prev).cloned() {
                    t.active = Some(prev);
                    return Ok(m);
                }
            }
            Err(RegistryError::Precondition(format!(
                "{task}: no earlier active version to roll back to"
            )))
        })
    }

    /// Drops a version that is not active; returns it (episodes on it keep it alive).
    pub fn unload(&self, task: &str, version: &str) -> Result<Arc<LoadedModel>, RegistryError> {
        self.update(|snap| {
            let t = task_mut(snap, task)?;
            if t.active.as_deref() == Some(version) {
                return Err(RegistryError::Precondition(format!(
                    "{task} version {version} is active; activate another version first"
                )));
            }
            let m = t.versions.remove(version).ok_or_else(|| {
                RegistryError::UnknownModel(format!("{task} version {version} is not loaded"))
            })?;
            t.history.retain(|v| v != version);
            if t.versions.is_empty() {
                snap.tasks.remove(task);
            }
            Ok(m)
        })
    }

    /// Applies an admin change to a copy of the snapshot and publishes it with one atomic
    /// store; a failed change publishes nothing. Changes are serialised; readers never wait.
    fn update<T>(
        &self,
        change: impl FnOnce(&mut Snapshot) -> Result<T, RegistryError>,
    ) -> Result<T, RegistryError> {
        let _w = self.write.lock().unwrap_or_else(|e| e.into_inner());
        let mut snap = (**self.snapshot.load()).clone();
        let out = change(&mut snap)?;
        self.snapshot.store(Arc::new(snap));
        Ok(out)
    }
}

fn task_mut<'a>(snap: &'a mut Snapshot, task: &str) -> Result<&'a mut TaskModels, RegistryError> {
    snap.tasks
        .get_mut(task)
        .ok_or_else(|| RegistryError::UnknownModel(format!("task '{task}' has no loaded versions")))
}

fn set_active(t: &mut TaskModels, version: &str) {
    if t.active.as_deref() == Some(version) {
        return;
    }
    if let Some(prev) = t.active.replace(version.to_string()) {
        t.history.push(prev);
    }
}

fn read_dirs(p: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(p)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && !p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    v.sort();
    v
}
