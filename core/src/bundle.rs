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
    /// Bundles written before `edge_features` existed read as the distance edge set's 2.
    #[serde(deserialize_with = "encoder_config_with_defaults")]
    pub encoder: GraphEncoderConfig,
    pub classifier: GoalClassifierConfig,
    pub reward: RewardParams,
    /// Discovered subtasks, each with its own encoder, goal and classifier (empty for a
    /// single-stage model: the full-task model is then the only stage).
    #[serde(default)]
    pub subtasks: Vec<SubtaskManifest>,
    /// How the subtasks were found (parameters, per-demo boundaries, quality).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub discovery: Option<DiscoveryRecord>,
    /// Server-side progression through the subtasks.
    #[serde(default)]
    pub progression: Progression,
    /// Training data summary, configuration and metrics.
    pub training: serde_json::Value,
    /// File name → SHA-256 (hex) of every weight file.
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubtaskManifest {
    pub index: usize,
    pub name: String,
    /// Directory (inside the bundle) of its `encoder.safetensors` and `goal.safetensors`.
    pub dir: String,
    pub reward: RewardParams,
    pub training: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscoveryRecord {
    pub config: crate::discovery::DiscoveryConfig,
    pub result: crate::discovery::Discovery,
    /// The UVD-style baseline on the same demos, for comparison.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uvd: Option<crate::discovery::Discovery>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Progression {
    /// An episode advances once the current subtask's classifier fired this many
    /// consecutive frames…
    pub hold_frames: u32,
    /// …with the scene at rest (no non-robot object moved by more than the activity
    /// threshold since the previous frame): an object still being carried through its
    /// target has not been placed yet.
    pub require_rest: bool,
}

impl Default for Progression {
    fn default() -> Self {
        Self {
            hold_frames: 3,
            require_rest: true,
        }
    }
}

/// Weights of one stage model, ready to be written.
pub struct StageWeights<'a> {
    pub encoder: &'a GraphEncoder,
    pub head: &'a GoalHead,
}

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: invalid manifest: {reason}", path.display())]
    Manifest { path: PathBuf, reason: String },
    #[error("{}: SHA-256 mismatch (manifest {expected}, file {actual})", path.display())]
    Hash {
        path: PathBuf,
        expected: String,
        actual: String,
    },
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
    /// The full-task model.
    pub model: RewardModel,
    /// One model per discovered subtask (empty for a single-stage task).
    pub subtasks: Vec<RewardModel>,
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

fn load_into<M: ModuleSnapshot>(
    module: &mut M,
    bytes: Vec<u8>,
    path: &Path,
) -> Result<(), BundleError> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes));
    let res = module
        .load_from(&mut store)
        .map_err(|e| BundleError::Shape {
            path: path.into(),
            reason: e.to_string(),
        })?;
    if !res.errors.is_empty() || !res.missing.is_empty() || !res.unused.is_empty() {
        let mut reasons: Vec<String> = res.errors.iter().map(|e| e.to_string()).collect();
        reasons.extend(
            res.missing
                .iter()
                .map(|(k, _)| format!("missing tensor {k}")),
        );
        reasons.extend(res.unused.iter().map(|k| format!("unexpected tensor {k}")));
        return Err(BundleError::Shape {
            path: path.into(),
            reason: reasons.join("; "),
        });
    }
    Ok(())
}

/// Copies a module's weights into `fresh` (typically on another device) through the
/// bundle's own byte format, so what training measures is exactly what the bundle serves.
pub fn reload_into<M: ModuleSnapshot>(trained: &M, mut fresh: M) -> M {
    let bytes = to_safetensors(trained);
    load_into(&mut fresh, bytes, Path::new("<in-memory>")).expect("reload trained weights");
    fresh
}

/// A manifest's own consistency (its scene already reindexed): format version, scene,
/// encoder and classifier shapes, subtask entries. The reason, when it is not.
fn check_manifest(manifest: &Manifest) -> Result<(), String> {
    if manifest.format_version != FORMAT_VERSION {
        return Err(format!(
            "format_version {} (this build reads {FORMAT_VERSION})",
            manifest.format_version
        ));
    }
    let s = &manifest.scene;
    if !(2..=3).contains(&s.box_dim)
        || s.origin.len() != s.box_dim
        || s.scale.is_nan()
        || s.scale <= 0.0
        || s.max_objects == 0
    {
        return Err(
            "scene: box_dim must be 2 or 3 with a matching origin, scale > 0, max_objects > 0"
                .into(),
        );
    }
    if manifest.encoder.box_dim != s.box_dim
        || manifest.encoder.num_classes != s.classes.len().max(1)
    {
        return Err("encoder config does not match the scene (box_dim / num_classes)".into());
    }
    if manifest.classifier.embedding != manifest.encoder.embedding {
        return Err("classifier.embedding differs from encoder.embedding".into());
    }
    manifest.activity.validate()?;
    let stages = std::iter::once(("reward", &manifest.reward)).chain(
        manifest
            .subtasks
            .iter()
            .map(|st| ("subtasks[].reward", &st.reward)),
    );
    for (field, reward) in stages {
        if let Some(p) = &reward.placement {
            check_placement(s, p).map_err(|e| format!("{field}.placement: {e}"))?;
        }
        for (k, leg) in reward
            .approach
            .iter()
            .flat_map(|a| a.then.iter().enumerate())
        {
            let at = format!("{field}.approach.then[{k}]");
            if s.slot(&leg.object).is_none() {
                return Err(format!(
                    "{at}.object: {:?} is not one of the scene's slots",
                    leg.object
                ));
            }
            check_placement(s, &leg.after).map_err(|e| format!("{at}.after: {e}"))?;
        }
    }
    for (i, st) in manifest.subtasks.iter().enumerate() {
        let simple = !st.dir.is_empty()
            && st
                .dir
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if st.index != i || !simple {
            return Err(format!(
                "subtasks[{i}]: index must be {i} and dir a plain name (got {:?})",
                st.dir
            ));
        }
    }
    Ok(())
}

/// A placement gate's objects are slots whose centres the scene's batches carry, and its
/// offset and tolerance have one entry per axis.
fn check_placement(
    s: &crate::SceneSpec,
    p: &crate::placement::PlacementGate,
) -> Result<(), String> {
    if !s.slot_centres {
        return Err("the scene does not carry slot centres (scene.slot_centres)".into());
    }
    for id in [&p.object, &p.target] {
        if s.slot(id).is_none() {
            return Err(format!("{id:?} is not one of the scene's slots"));
        }
    }
    let n = crate::placement::offset_len(p.planar, s.box_dim);
    if p.offset.len() != n || p.tolerance.len() != n {
        return Err(format!("offset and tolerance need {n} entries"));
    }
    Ok(())
}

/// The bytes of the bundle file `rel` (under `dir`), checked against the manifest's hash.
fn read_verified(
    dir: &Path,
    manifest: &Manifest,
    rel: &str,
) -> Result<(PathBuf, Vec<u8>), BundleError> {
    let expected = manifest
        .files
        .get(rel)
        .ok_or_else(|| BundleError::Manifest {
            path: dir.join(MANIFEST),
            reason: format!("files: no entry for {rel}"),
        })?;
    let p = dir.join(rel);
    let bytes = std::fs::read(&p).map_err(io(&p))?;
    let actual = sha256_hex(&bytes);
    if &actual != expected {
        return Err(BundleError::Hash {
            path: p,
            expected: expected.clone(),
            actual,
        });
    }
    Ok((p, bytes))
}

/// One stage's model from the weight files under `dir/prefix` (both verified first).
fn load_stage(
    dir: &Path,
    manifest: &Manifest,
    prefix: &str,
    params: &RewardParams,
    device: &Device,
) -> Result<RewardModel, BundleError> {
    let (enc_path, enc_bytes) = read_verified(dir, manifest, &format!("{prefix}{ENCODER_FILE}"))?;
    let (goal_path, goal_bytes) = read_verified(dir, manifest, &format!("{prefix}{GOAL_FILE}"))?;
    let mut encoder = manifest.encoder.init(device);
    load_into(&mut encoder, enc_bytes, &enc_path)?;
    let mut head = GoalHead {
        classifier: manifest.classifier.init(device),
        goal_embedding: Param::from_tensor(Tensor::zeros([manifest.encoder.embedding], device)),
    };
    load_into(&mut head, goal_bytes, &goal_path)?;
    let goal = head
        .goal_embedding
        .val()
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| BundleError::Shape {
            path: goal_path.clone(),
            reason: format!("goal_embedding: {e:?}"),
        })?;
    Ok(RewardModel::new(
        manifest.scene.clone(),
        manifest.activity,
        params.clone(),
        goal,
        encoder,
        head.classifier,
        device.clone(),
    ))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |source| BundleError::Io {
        path: path.into(),
        source,
    }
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
    pub fn write(
        out: &Path,
        mut manifest: Manifest,
        full: StageWeights,
        subtasks: &[StageWeights],
    ) -> Result<PathBuf, BundleError> {
        assert_eq!(
            manifest.subtasks.len(),
            subtasks.len(),
            "one set of weights per subtask"
        );
        std::fs::create_dir_all(out).map_err(io(out))?;
        manifest.version = next_version(out);
        let dir = out.join(&manifest.version);
        let staging = out.join(format!(
            ".staging-{}-{}",
            manifest.version,
            std::process::id()
        ));
        std::fs::create_dir_all(&staging).map_err(io(&staging))?;
        manifest.files.clear();
        let mut stages = vec![(String::new(), &full)];
        stages.extend(
            manifest
                .subtasks
                .iter()
                .map(|s| format!("{}/", s.dir))
                .zip(subtasks),
        );
        for (prefix, w) in stages {
            if !prefix.is_empty() {
                std::fs::create_dir_all(staging.join(&prefix)).map_err(io(&staging))?;
            }
            for (name, bytes) in [
                (ENCODER_FILE, to_safetensors(w.encoder)),
                (GOAL_FILE, to_safetensors(w.head)),
            ] {
                let rel = format!("{prefix}{name}");
                manifest.files.insert(rel.clone(), sha256_hex(&bytes));
                let p = staging.join(&rel);
                std::fs::write(&p, bytes).map_err(io(&p))?;
            }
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
        let bad = |reason: String| BundleError::Manifest {
            path: mpath.clone(),
            reason,
        };
        let mut manifest: Manifest =
            serde_json::from_slice(&mbytes).map_err(|e| bad(e.to_string()))?;
        manifest.scene.reindex();
        check_manifest(&manifest).map_err(bad)?;
        let model = load_stage(dir, &manifest, "", &manifest.reward, device)?;
        let subtasks = manifest
            .subtasks
            .iter()
            .map(|s| load_stage(dir, &manifest, &format!("{}/", s.dir), &s.reward, device))
            .collect::<Result<Vec<_>, _>>()?;
        let bundle = Self {
            dir: dir.into(),
            hash: sha256_hex(&mbytes),
            manifest,
            model,
            subtasks,
        };
        bundle.smoke_test()?;
        Ok(bundle)
    }

    /// The stage models in progression order: the subtasks, or the full-task model alone.
    pub fn stages(&self) -> Vec<&RewardModel> {
        if self.subtasks.is_empty() {
            vec![&self.model]
        } else {
            self.subtasks.iter().collect()
        }
    }

    /// One forward pass of every stage model on a synthetic frame; every output must be finite.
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
                center: s
                    .origin
                    .iter()
                    .map(|o| o + 0.1 * i as f32 * s.scale)
                    .collect(),
                half_extents: vec![0.05 * s.scale; s.box_dim],
                orientation: vec![],
            })
            .collect();
        for (i, m) in std::iter::once(&self.model)
            .chain(&self.subtasks)
            .enumerate()
        {
            match m.score_trajectory(&[objects.as_slice()]).first() {
                Some(sc) if sc.reward.is_finite() && sc.goal_prob.is_finite() => {}
                other => {
                    return Err(BundleError::Smoke {
                        path: self.dir.clone(),
                        reason: format!("stage model {i}: non-finite output {other:?}"),
                    })
                }
            }
        }
        Ok(())
    }
}

/// A goal head from a classifier and a goal embedding.
pub fn goal_head(classifier: GoalClassifier, goal: &[f32], device: &Device) -> GoalHead {
    GoalHead {
        classifier,
        goal_embedding: Param::from_tensor(Tensor::from_data(
            TensorData::new(goal.to_vec(), [goal.len()]),
            device,
        )),
    }
}

/// burn's `Config` derive fills defaults in its builder, not when deserialising: fields
/// added since a bundle was written are filled in here.
fn encoder_config_with_defaults<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<GraphEncoderConfig, D::Error> {
    let mut v = serde_json::Value::deserialize(d)?;
    if let Some(map) = v.as_object_mut() {
        map.entry("edge_features")
            .or_insert(serde_json::json!(crate::scene::EDGE_FEATURES));
    }
    serde_json::from_value(v).map_err(serde::de::Error::custom)
}
