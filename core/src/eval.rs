//! The reward-quality report (DESIGN 2.8, `gordon eval`): reward discrimination ρ on
//! validation successes vs failures, on clean frames and under detection noise, for ours,
//! the robot-included ablation and the GraphIRL-style baseline; with `--negatives`, hard
//! negatives by kind against fresh successes ([`negatives`]).
//!
//! ρ is [`discrimination`] of the per-episode summed dense reward `−s·‖z − z_g‖`, exactly as
//! `gordon profile` computes it. Everything in [`EvalReport`] is a function of the inputs and
//! seeds; wall-clock times are kept apart in [`EvalOutcome::timings`].

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::baseline::train_graphirl;
use crate::config::{SubtaskMode, TrainConfig};
/// Moved to [`crate::dataset`] (kept here: eval callers name it so).
pub use crate::dataset::without_robot_flags;
use crate::dataset::{Dataset, Episode};
use crate::metrics::discrimination;
use crate::noise::DetectionNoise;
use crate::reward::RewardModel;
use crate::scene::SceneSpec;
use crate::train::{train_model, TrainError, TrainReport};

pub mod negatives;

use negatives::{
    evaluate_variant, model_scores, EpisodeScores, NegativeSet, NegativesReport, Prepared,
    VariantNegatives,
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Our model: a given bundle, or trained with the normal trainer.
    Ours,
    /// Ablation: ours trained and scored with every robot flag cleared (the robot is an
    /// ordinary node: not masked, activity-weighted like the others).
    Robot,
    /// The GraphIRL-style encoder baseline.
    Graphirl,
}

impl Variant {
    pub const ALL: [Variant; 3] = [Variant::Ours, Variant::Robot, Variant::Graphirl];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Ours => "ours",
            Variant::Robot => "robot",
            Variant::Graphirl => "graphirl",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("validation set: {0}")]
    Validation(String),
    #[error("training set: {0}")]
    Train(String),
    #[error("{variant}: {source}")]
    Variant {
        variant: &'static str,
        source: TrainError,
    },
    /// A frame of the fresh successes or of a negatives file (the message names the file).
    #[error("{0}")]
    Negatives(String),
}

/// Mean per-episode return of successes and failures, and their ratio ρ.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Discrimination {
    pub rho: Option<f64>,
    pub mean_return_success: f64,
    pub mean_return_failure: f64,
    /// Per-episode returns, in the order of [`EvalReport::episodes`].
    pub returns: Vec<f64>,
}

/// ρ of a dense reward over `val` (every episode, in order).
pub fn discrimination_of(
    val: &Dataset,
    mut dense: impl FnMut(&Episode) -> Vec<f64>,
) -> Discrimination {
    let (mut pos, mut neg, mut returns) = (vec![], vec![], vec![]);
    for ep in &val.episodes {
        let r = dense(ep);
        returns.push(r.iter().sum::<f64>());
        if ep.success {
            pos.push(r)
        } else {
            neg.push(r)
        }
    }
    let mean = |eps: &[Vec<f64>]| {
        if eps.is_empty() {
            f64::NAN
        } else {
            eps.iter().map(|r| r.iter().sum::<f64>()).sum::<f64>() / eps.len() as f64
        }
    };
    Discrimination {
        rho: discrimination(&pos, &neg),
        mean_return_success: mean(&pos),
        mean_return_failure: mean(&neg),
        returns,
    }
}

/// Dense reward `−s·‖z − z_g‖` (plus the approach term) of every frame, as `gordon profile` computes it.
pub fn dense_reward(model: &RewardModel, ep: &Episode) -> Vec<f64> {
    let s = model.params.distance_scale;
    model
        .score_episode(ep)
        .iter()
        .map(|x| x.dense(s) as f64)
        .collect()
}

fn check_frames(spec: &SceneSpec, data: &Dataset, what: &str) -> Result<(), String> {
    for f in data.episodes.iter().flat_map(|e| &e.frames) {
        spec.check(&f.objects)
            .map_err(|e| format!("{what} episode '{}' step {}: {e}", f.episode, f.step))?;
    }
    Ok(())
}

#[derive(Debug, Clone, Serialize)]
pub struct VariantReport {
    /// ρ on clean validation frames.
    pub rho: Option<f64>,
    /// ρ with detection noise on every validation frame.
    pub rho_noise: Option<f64>,
    pub clean: Discrimination,
    pub noise: Discrimination,
    pub distance_scale: f32,
    /// Where the model came from and what its training measured (no timings).
    pub model: serde_json::Value,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeInfo {
    pub id: String,
    pub success: bool,
    pub frames: usize,
}

/// Every number of the report; deterministic for the inputs and seeds.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub val_successes: usize,
    pub val_failures: usize,
    pub train_successes: usize,
    pub train_failures: usize,
    pub noise: DetectionNoise,
    /// The training config of every trained variant.
    pub config: TrainConfig,
    pub episodes: Vec<EpisodeInfo>,
    pub variants: BTreeMap<String, VariantReport>,
    /// With `--negatives`: per variant, per kind, end_win, ρ and goal_fp, and the fresh
    /// successes' goal recall and Spearman ([`negatives`]). Absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub negatives: Option<NegativesReport>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    /// Training (0 for a given bundle).
    pub train_seconds: f64,
    /// Scoring the validation set, clean and noisy.
    pub score_seconds: f64,
}

pub struct EvalOutcome {
    pub report: EvalReport,
    pub timings: BTreeMap<String, Timing>,
}

pub struct EvalInput<'a> {
    /// Successful demos (failures, if any, serve the trainer's `τ_c` as in `gordon train`).
    pub train: &'a Dataset,
    /// Validation successes and failures.
    pub val: &'a Dataset,
    /// Our model from a bundle, with a description for the report; `None` trains one.
    pub model: Option<(&'a RewardModel, serde_json::Value)>,
    pub cfg: &'a TrainConfig,
    pub noise: DetectionNoise,
    pub variants: &'a [Variant],
    /// Fresh successes and hard negatives by kind (`--negatives`).
    pub negatives: Option<&'a NegativeSet>,
    pub progress: bool,
}

fn trained_info(r: &TrainReport) -> serde_json::Value {
    json!({
        "source": "trained",
        "train_demos": r.train_demos,
        "trainer_validation_demos": r.validation_demos,
        "trainer_failures": r.failures,
        "steps": r.steps,
        "final_loss": r.losses.last(),
        "trainer_rho": r.rho,
        "train_spearman_mean": r.train_spearman_mean,
    })
}

/// The validation set and, with `--negatives`, the negatives set, clean and noisy, as
/// each kind of variant scores them.
struct Inputs<'a> {
    val: &'a Dataset,
    noisy: Dataset,
    val_cleared: Dataset,
    noisy_cleared: Dataset,
    negatives: Option<Prepared>,
    negatives_cleared: Option<Prepared>,
}

impl<'a> Inputs<'a> {
    fn new(val: &'a Dataset, noise: &DetectionNoise, negatives: Option<&NegativeSet>) -> Self {
        let noisy = noise.apply(val);
        let (val_cleared, noisy_cleared) = (without_robot_flags(val), without_robot_flags(&noisy));
        let negatives = negatives.map(|n| Prepared::new(n, noise));
        let negatives_cleared = negatives.as_ref().map(Prepared::cleared);
        Self {
            val,
            noisy,
            val_cleared,
            noisy_cleared,
            negatives,
            negatives_cleared,
        }
    }
}

/// One variant's numbers, with the time its training took and when scoring started.
struct Scored {
    train_seconds: f64,
    score_started: Instant,
    clean: Discrimination,
    noise: Discrimination,
    scale: f32,
    info: serde_json::Value,
    negatives: Option<VariantNegatives>,
}

fn check_negatives(set: Option<&Prepared>, spec: &SceneSpec, name: &str) -> Result<(), EvalError> {
    set.map_or(Ok(()), |s| s.check(spec))
        .map_err(|e| EvalError::Negatives(format!("{name}: {e}")))
}

/// Ours or the robot-included ablation: a [`RewardModel`], given or trained.
fn score_reward_model(
    v: Variant,
    input: &EvalInput,
    cfg: &TrainConfig,
    sets: &Inputs,
    started: Instant,
) -> Result<Scored, EvalError> {
    let name = v.name();
    let trained;
    let (model, info) = match (&input.model, v) {
        (Some((m, info)), Variant::Ours) => (*m, info.clone()),
        _ => {
            let (data, cfg) = if v == Variant::Robot {
                // The robot's boxes are in its graph: no approach term (which reads the
                // effector a masked graph cannot see, and needs robot flags to find it).
                (without_robot_flags(input.train), cfg.without_approach())
            } else {
                (input.train.clone(), cfg.clone())
            };
            let (m, report) = train_model(&data, &cfg, name, input.progress).map_err(|source| {
                EvalError::Variant {
                    variant: name,
                    source,
                }
            })?;
            trained = m;
            (&trained, trained_info(&report))
        }
    };
    let train_seconds = started.elapsed().as_secs_f64();
    let score_started = Instant::now();
    let robot = v == Variant::Robot;
    let (clean_val, noisy_val) = if robot {
        (&sets.val_cleared, &sets.noisy_cleared)
    } else {
        (sets.val, &sets.noisy)
    };
    check_frames(&model.scene, clean_val, "validation")
        .map_err(|e| EvalError::Validation(format!("{name}: {e}")))?;
    check_frames(&model.scene, noisy_val, "noisy validation")
        .map_err(|e| EvalError::Validation(format!("{name}: {e}")))?;
    let negatives = if robot {
        sets.negatives_cleared.as_ref()
    } else {
        sets.negatives.as_ref()
    };
    check_negatives(negatives, &model.scene, name)?;
    let clean = discrimination_of(clean_val, |ep| dense_reward(model, ep));
    let noise = discrimination_of(noisy_val, |ep| dense_reward(model, ep));
    let negatives = negatives
        .map(|n| evaluate_variant(n, model.params.goal_fraction, |ep| model_scores(model, ep)));
    Ok(Scored {
        train_seconds,
        score_started,
        clean,
        noise,
        scale: model.params.distance_scale,
        info,
        negatives,
    })
}

/// The GraphIRL-style baseline: trained, no goal classifier.
fn score_graphirl(
    input: &EvalInput,
    cfg: &TrainConfig,
    sets: &Inputs,
    started: Instant,
) -> Result<Scored, EvalError> {
    let name = Variant::Graphirl.name();
    let (model, report) =
        train_graphirl(input.train, cfg, input.progress).map_err(|source| EvalError::Variant {
            variant: name,
            source,
        })?;
    let train_seconds = started.elapsed().as_secs_f64();
    let score_started = Instant::now();
    check_frames(&model.scene, sets.val, "validation")
        .map_err(|e| EvalError::Validation(format!("{name}: {e}")))?;
    check_frames(&model.scene, &sets.noisy, "noisy validation")
        .map_err(|e| EvalError::Validation(format!("{name}: {e}")))?;
    check_negatives(sets.negatives.as_ref(), &model.scene, name)?;
    let clean = discrimination_of(sets.val, |ep| model.dense(ep));
    let noise = discrimination_of(&sets.noisy, |ep| model.dense(ep));
    let goal_fraction = cfg.classifier.goal_fraction;
    let negatives = sets.negatives.as_ref().map(|n| {
        evaluate_variant(n, goal_fraction, |ep| EpisodeScores {
            id: ep.id.clone(),
            dense: model.dense(ep),
            goal: None,
        })
    });
    let mut info = serde_json::to_value(&report).expect("report serialises");
    info["source"] = json!("trained");
    info["encoder"] = json!({"hidden": model.config.hidden, "embedding": model.config.embedding, "classes": "one-hot"});
    Ok(Scored {
        train_seconds,
        score_started,
        clean,
        noise,
        scale: model.distance_scale,
        info,
        negatives,
    })
}

fn check_inputs(input: &EvalInput) -> Result<(), EvalError> {
    let val = input.val;
    let (n_pos, n_neg) = (val.successes().count(), val.failures().count());
    if n_neg == 0 {
        return Err(EvalError::Validation(format!(
            "no failed episodes among {} (ρ compares successes with failures: mark failures with `success: false` on their last frame or put them in a file named *fail*)",
            val.episodes.len()
        )));
    }
    if n_pos == 0 {
        return Err(EvalError::Validation(format!(
            "no successful episodes among {} (ρ compares successes with failures)",
            val.episodes.len()
        )));
    }
    if input.train.box_dim != val.box_dim {
        return Err(EvalError::Validation(format!(
            "{}D boxes, the training set has {}D boxes",
            val.box_dim, input.train.box_dim
        )));
    }
    if let Some(n) = input.negatives {
        let sets = std::iter::once((&n.fresh_source, &n.fresh))
            .chain(n.kinds.iter().map(|k| (&k.file, &k.data)));
        for (path, d) in sets {
            if d.box_dim != input.train.box_dim {
                return Err(EvalError::Negatives(format!(
                    "{}: {}D boxes, the training set has {}D boxes",
                    path.display(),
                    d.box_dim,
                    input.train.box_dim
                )));
            }
        }
    }
    let needs_training =
        input.variants.iter().any(|v| *v != Variant::Ours) || input.model.is_none();
    if needs_training && input.train.successes().next().is_none() {
        return Err(EvalError::Train("no successful demos".into()));
    }
    Ok(())
}

/// Runs every requested variant.
pub fn evaluate(input: EvalInput) -> Result<EvalOutcome, EvalError> {
    check_inputs(&input)?;
    let val = input.val;
    // Only the full-task model's dense reward enters ρ.
    let mut cfg = input.cfg.clone();
    cfg.subtasks = SubtaskMode::Off;
    let sets = Inputs::new(val, &input.noise, input.negatives);
    let (mut variants, mut timings) = (BTreeMap::new(), BTreeMap::new());
    let mut negatives = input.negatives.map(NegativesReport::new);
    let mut order: Vec<Variant> = input.variants.to_vec();
    order.sort();
    order.dedup();
    for v in order {
        let name = v.name();
        let started = Instant::now();
        tracing::info!(variant = name, "evaluating");
        let s = match v {
            Variant::Ours | Variant::Robot => score_reward_model(v, &input, &cfg, &sets, started)?,
            Variant::Graphirl => score_graphirl(&input, &cfg, &sets, started)?,
        };
        let (train_seconds, score_seconds) =
            (s.train_seconds, s.score_started.elapsed().as_secs_f64());
        tracing::info!(variant = name, rho = ?s.clean.rho, rho_noise = ?s.noise.rho, train_seconds, score_seconds, "evaluated");
        timings.insert(
            name.to_string(),
            Timing {
                train_seconds,
                score_seconds,
            },
        );
        if let (Some(report), Some(n)) = (negatives.as_mut(), s.negatives) {
            report.variants.insert(name.to_string(), n);
        }
        variants.insert(
            name.to_string(),
            VariantReport {
                rho: s.clean.rho,
                rho_noise: s.noise.rho,
                clean: s.clean,
                noise: s.noise,
                distance_scale: s.scale,
                model: s.info,
            },
        );
    }
    let report = EvalReport {
        val_successes: val.successes().count(),
        val_failures: val.failures().count(),
        train_successes: input.train.successes().count(),
        train_failures: input.train.failures().count(),
        noise: input.noise,
        config: cfg,
        episodes: val
            .episodes
            .iter()
            .map(|e| EpisodeInfo {
                id: e.id.clone(),
                success: e.success,
                frames: e.len(),
            })
            .collect(),
        variants,
        negatives,
    };
    Ok(EvalOutcome { report, timings })
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::dataset::{DatasetFrame, ObjectBox};

    fn episode(id: &str, success: bool, frames: usize) -> Episode {
        // Through serde: optional fields keep their defaults.
        let o: ObjectBox = serde_json::from_value(json!({"id": "hand", "class": "robot", "robot": true, "center": [0.0, 0.0], "half_extents": [0.1, 0.1]})).unwrap();
        Episode {
            id: id.into(),
            source: PathBuf::from("v.jsonl"),
            success,
            frames: (0..frames)
                .map(|t| DatasetFrame {
                    episode: id.into(),
                    step: t as u64,
                    objects: vec![o.clone()],
                    stages: Default::default(),
                    success: Some(success),
                })
                .collect(),
        }
    }

    #[test]
    fn discrimination_of_sums_dense_rewards_per_episode() {
        let val = Dataset {
            episodes: vec![episode("s", true, 2), episode("f", false, 4)],
            box_dim: 2,
        };
        let d = discrimination_of(&val, |ep| vec![-0.5; ep.len()]);
        assert_eq!(d.returns, vec![-1.0, -2.0]);
        assert_eq!(d.rho, Some(0.5));
        assert!(without_robot_flags(&val)
            .episodes
            .iter()
            .flat_map(|e| &e.frames)
            .flat_map(|f| &f.objects)
            .all(|o| !o.robot));
    }

    #[test]
    fn validation_without_failures_is_refused_by_name() {
        let val = Dataset {
            episodes: vec![episode("s", true, 4)],
            box_dim: 2,
        };
        let cfg = TrainConfig::default();
        let input = EvalInput {
            train: &val,
            val: &val,
            model: None,
            cfg: &cfg,
            noise: DetectionNoise::default(),
            variants: &Variant::ALL,
            negatives: None,
            progress: false,
        };
        let e = evaluate(input).err().expect("no failures").to_string();
        assert!(e.starts_with("validation set: no failed episodes"), "{e}");
    }
}
