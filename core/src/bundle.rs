//! Versioned model bundles (DESIGN 3.3): `DIR/<version>/manifest.json` plus safetensors
//! weights, each file's SHA-256 in the manifest. Loading verifies hashes and shapes and runs
//! a smoke forward pass before the model may serve.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::{Module, Param};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::activity::ActivityConfig;
use crate::dataset::ObjectBox;
use crate::model::{GoalClassifier, GoalClassifierConfig, GraphEncoder, GraphEncoderConfig};
use crate::reward::{RewardModel, RewardParams};
use crate::scene::SceneSpec;

pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST: &str = "manifest.json";
pub const ENCODER_FILE: &str = "encoder.safetensors";
pub const GOAL_FILE: &str = "goal.safetensors";

/// The goal classifier and goal embedding, stored together.
#[derive(Module, Debug)]
pub struct GoalHead {
    pub classifier: GoalClassifier,
    pub goal_embedding: Param<Tensor<1>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub task: String,
    pub version: String,
    pub scene: SceneSpec,
    pub activity: ActivityConfig,
    pub encoder: GraphEncoderConfig,
    pub classifier: GoalClassifierConfig,
    pub reward: RewardParams,
    /// Discovered subtasks (filled by subtask discovery; empty for a single-stage model).
    #[serde(default)]
    pub subtasks: Vec<serde_json::Value>,
    /// Training data summary, configuration and metrics.
    pub training: serde_json::Value,
    /// File name → SHA-256 (hex) of every weight file.
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: invalid manifest: {reason}", path.display())]
    Manifest { path: PathBuf, reason: String },
    #[error("{}: SHA-256 mismatch (manifest {expected}, file {actual})", path.display())]
    Hash { path: PathBuf, expected: String, actual: String },
    #[error("{}: weights do not fit the manifest: {reason}", path.display())]
    Shape { path: PathBuf, reason: String },
    #[error("{}: smoke forward pass failed: {reason}", path.display())]
    Smoke { path: PathBuf, reason: String },
}

/// A loaded, verified bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// SHA-256 of the manifest file, which pins every weight file: the model's identity.
    pub hash: String,
    pub model: RewardModel,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn to_safetensors<M: ModuleSnapshot>(module: &M) -> Vec<u8> {
    // No metadata: the bytes must depend on the weights only (same seed → same file).
    let mut store = SafetensorsStore::from_bytes(None).clear_metadata();
    module.save_into(&mut store).expect("in-memory safetensors");
    store.get_bytes().expect("in-memory safetensors")
}

fn load_into<M: ModuleSnapshot>(module: &mut M, bytes: Vec<u8>, path: &Path) -> Result<(), BundleError> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes));
    let res = module.load_from(&mut store).map_err(|e| BundleError::Shape { path: path.into(), reason: e.to_string() })?;
    if !res.errors.is_empty() || !res.missing.is_empty() || !res.unused.is_empty() {
        let mut reasons: Vec<String> = res.errors.iter().map(|e| e.to_string()).collect();
        reasons.extend(res.missing.iter().map(|(k, _)| format!("missing tensor {k}")));
        reasons.extend(res.unused.iter().map(|k| format!("unexpected tensor {k}")));
        return Err(BundleError::Shape { path: path.into(), reason: reasons.join("; ") });
    }
    Ok(())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |source| BundleError::Io { path: path.into(), source }
}

/// Next free numeric version under `dir` (1, 2, …).
pub fn next_version(dir: &Path) -> String {
    let max = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u64>().ok())
        .max()
        .unwrap_or(0);
    (max + 1).to_string()
}

impl Bundle {
    /// Writes `out/<version>/` atomically (staged in a hidden sibling, then renamed).
    /// Fills in `manifest.version` and `manifest.files`.
    pub fn write(out: &Path, mut manifest: Manifest, encoder: &GraphEncoder, head: &GoalHead) -> Result<PathBuf, BundleError> {
        std::fs::create_dir_all(out).map_err(io(out))?;
        manifest.version = next_version(out);
        let dir = out.join(&manifest.version);
        let staging = out.join(format!(".staging-{}-{}", manifest.version, std::process::id()));
        std::fs::create_dir_all(&staging).map_err(io(&staging))?;
        manifest.files.clear();
        for (name, bytes) in [(ENCODER_FILE, to_safetensors(encoder)), (GOAL_FILE, to_safetensors(head))] {
            manifest.files.insert(name.to_string(), sha256_hex(&bytes));
            let p = staging.join(name);
            std::fs::write(&p, bytes).map_err(io(&p))?;
        }
        let text = serde_json::to_string_pretty(&manifest).expect("manifest serialises");
        let p = staging.join(MANIFEST);
        std::fs::write(&p, text + "\n").map_err(io(&p))?;
        std::fs::rename(&staging, &dir).map_err(io(&dir))?;
        Ok(dir)
    }

    /// Loads and verifies `dir` (a version directory holding `manifest.json`).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, BundleError> {
        let mpath = dir.join(MANIFEST);
        let mbytes = std::fs::read(&mpath).map_err(io(&mpath))?;
        let mut manifest: Manifest =
            serde_json::from_slice(&mbytes).map_err(|e| BundleError::Manifest { path: mpath.clone(), reason: e.to_string() })?;
        let bad = |reason: String| BundleError::Manifest { path: mpath.clone(), reason };
        if manifest.format_version != FORMAT_VERSION {
            return Err(bad(format!("format_version {} (this build reads {FORMAT_VERSION})", manifest.format_version)));
        }
        manifest.scene.reindex();
        let s = &manifest.scene;
        if !(2..=3).contains(&s.box_dim) || s.origin.len() != s.box_dim || !(s.scale > 0.0) || s.max_objects == 0 {
            return Err(bad("scene: box_dim must be 2 or 3 with a matching origin, scale > 0, max_objects > 0".into()));
        }
        if manifest.encoder.box_dim != s.box_dim || manifest.encoder.num_classes != s.classes.len().max(1) {
            return Err(bad("encoder config does not match the scene (box_dim / num_classes)".into()));
        }
        if manifest.classifier.embedding != manifest.encoder.embedding {
            return Err(bad("classifier.embedding differs from encoder.embedding".into()));
        }
        let mut weights = BTreeMap::new();
        for name in [ENCODER_FILE, GOAL_FILE] {
            let expected = manifest.files.get(name).ok_or_else(|| bad(format!("files: no entry for {name}")))?;
            let p = dir.join(name);
            let bytes = std::fs::read(&p).map_err(io(&p))?;
            let actual = sha256_hex(&bytes);
            if &actual != expected {
                return Err(BundleError::Hash { path: p, expected: expected.clone(), actual });
            }
            weights.insert(name, bytes);
        }
        let mut encoder = manifest.encoder.init(device);
        load_into(&mut encoder, weights.remove(ENCODER_FILE).unwrap(), &dir.join(ENCODER_FILE))?;
        let mut head = GoalHead {
            classifier: manifest.classifier.init(device),
            goal_embedding: Param::from_tensor(Tensor::zeros([manifest.encoder.embedding], device)),
        };
        load_into(&mut head, weights.remove(GOAL_FILE).unwrap(), &dir.join(GOAL_FILE))?;
        let goal = head.goal_embedding.val().into_data().try_to_vec::<f32>().map_err(|e| BundleError::Shape {
            path: dir.join(GOAL_FILE),
            reason: format!("goal_embedding: {e:?}"),
        })?;
        let model = RewardModel::new(manifest.scene.clone(), manifest.activity, manifest.reward.clone(), goal, encoder, head.classifier, device.clone());
        let bundle = Self { dir: dir.into(), hash: sha256_hex(&mbytes), manifest, model };
        bundle.smoke_test()?;
        Ok(bundle)
    }

    /// One forward pass on a synthetic frame; every output must be finite.
    fn smoke_test(&self) -> Result<(), BundleError> {
        let s = &self.manifest.scene;
        let objects: Vec<ObjectBox> = s
            .slots
            .iter()
            .take(s.max_objects)
            .enumerate()
            .map(|(i, id)| ObjectBox {
                id: id.clone(),
                class: s.classes.first().cloned().unwrap_or_default(),
                robot: false,
                center: s.origin.iter().map(|o| o + 0.1 * i as f32 * s.scale).collect(),
                half_extents: vec![0.05 * s.scale; s.box_dim],
            })
            .collect();
        let scores = self.model.score_trajectory(&[objects.as_slice()]);
        match scores.first() {
            Some(sc) if sc.reward.is_finite() && sc.goal_prob.is_finite() => Ok(()),
            other => Err(BundleError::Smoke { path: self.dir.clone(), reason: format!("non-finite output {other:?}") }),
        }
    }
}

/// A goal head from a classifier and a goal embedding.
pub fn goal_head(classifier: GoalClassifier, goal: &[f32], device: &Device) -> GoalHead {
    GoalHead {
        classifier,
        goal_embedding: Param::from_tensor(Tensor::from_data(TensorData::new(goal.to_vec(), [goal.len()]), device)),
    }
}
