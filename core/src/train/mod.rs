//! `gordon train`: self-supervised encoder training (TCC + reconstruction), then the goal
//! embedding, distance scale, goal classifier and its threshold, then a bundle
//! (DESIGN 2.4–2.5, 3.3). Deterministic for a seed.
//!
//! [`encoder`] trains the encoder, [`goal`] fits `z_g` and `s`, [`classifier`] the goal
//! classifier, [`threshold`] its `τ_c`, [`validate`] measures the stage, [`split`] divides
//! the dataset. This module runs the stages and writes the bundle.

mod approach;
mod classifier;
mod encoder;
mod goal;
mod progress;
mod split;
mod threshold;
mod validate;

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::activity::ActivityConfig;
use crate::approach::Approach;
use crate::bundle::{
    goal_head, Bundle, BundleError, DiscoveryRecord, GoalHead, Manifest, Progression, StageWeights,
    SubtaskManifest, FORMAT_VERSION,
};
use crate::config::{SubtaskMode, TrainConfig};
use crate::dataset::{Dataset, Episode};
use crate::device;
use crate::discovery::{self, DemoSegmentation, Discovery, Method, UvdConfig};
use crate::model::{GoalClassifier, GoalClassifierConfig, GraphEncoder};
use crate::placement::PlacementGate;
use crate::rest::{RestGate, SceneMotion};
use crate::reward::{RewardModel, RewardParams};
use crate::scene::SceneSpec;

pub use crate::reward::l2;
pub(crate) use encoder::{progress_bar, sample_batch};
pub use goal::goal_and_scale;
pub(crate) use split::{split, Split};
pub use validate::{LossLog, TrainReport};

use classifier::{classifier_examples, train_classifier};
use encoder::{encoder_config, train_encoder};
use goal::{fitted_goal, segment_embeddings};
use threshold::select_threshold;
use validate::{segment_scores, stage_report, Measured};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("not enough data: {0}")]
    Data(String),
    #[error(transparent)]
    Bundle(#[from] BundleError),
}

pub struct TrainOutcome {
    pub bundle_dir: PathBuf,
    /// The full-task model's report.
    pub report: TrainReport,
    pub discovery: Option<DiscoveryRecord>,
    pub subtask_reports: Vec<TrainReport>,
}

/// Frames labelled goal at the end of a sequence of `len`: `⌈fraction·len⌉`, in `1..=len`.
fn goal_frames(len: usize, fraction: f32) -> usize {
    ((fraction * len as f32).ceil() as usize).clamp(1, len)
}

/// Frames `start..=end` of an episode: a whole demo, or one subtask's segment of it.
#[derive(Debug, Clone, Copy)]
pub struct Segment<'a> {
    pub episode: &'a Episode,
    pub start: usize,
    pub end: usize,
}

impl<'a> Segment<'a> {
    pub fn whole(episode: &'a Episode) -> Self {
        Self {
            episode,
            start: 0,
            end: episode.len() - 1,
        }
    }
    pub fn len(&self) -> usize {
        self.end + 1 - self.start
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn slice<T: Clone>(v: Vec<T>, seg: &Segment) -> Vec<T> {
    v[seg.start..=seg.end].to_vec()
}

/// What one stage model (the full task, or one subtask) trains on, and how.
struct Stage<'s, 'a> {
    /// Names the progress bar and log lines.
    label: &'s str,
    train: &'s [Segment<'a>],
    val: &'s [Segment<'a>],
    /// Negatives for `τ_c` and ρ (none for subtasks but the last: failures may complete
    /// early ones).
    failures: &'s [&'a Episode],
    /// Negatives the goal classifier trains on (as `failures`).
    classifier_failures: &'s [&'a Episode],
    spec: &'s SceneSpec,
    cfg: &'s TrainConfig,
    /// Encoder steps.
    steps: usize,
    negative_fraction: f32,
    progress: bool,
    /// The stage's approach term, fitted on `train` (none when off).
    approach: Option<Approach>,
    /// The stage's rest gate, fitted on `train` (none when off).
    rest: Option<RestGate>,
    /// The stage's placement gate, fitted on `train` (none when off).
    placement: Option<PlacementGate>,
}

/// The approach term of a stage trained on `train` (none when the config has it off).
fn stage_approach(train: &[Segment], spec: &SceneSpec, cfg: &TrainConfig) -> Option<Approach> {
    let effector = spec.effector_point()?;
    let mut fitted = approach::fit(train, effector, spec.hand.as_deref(), &cfg.approach);
    if let Some(a) = fitted.as_mut().filter(|_| cfg.approach.sequence) {
        a.then = approach::fit_legs(train, effector, &a.object, &cfg.approach, &cfg.placement);
    }
    tracing::info!(?effector, approach = ?fitted, "approach term");
    fitted
}

/// The rest gate of a stage trained on `train`: from the motion at each segment's last
/// frame, the episode observed from its start (none when the config has it off).
fn stage_rest(train: &[Segment], cfg: &TrainConfig) -> Option<RestGate> {
    if !cfg.rest.enabled {
        return None;
    }
    let ends = train.iter().map(|s| {
        SceneMotion::after(
            s.episode.frames[..=s.end]
                .iter()
                .map(|f| f.objects.as_slice()),
        )
    });
    let fitted = RestGate::fit(ends, &cfg.rest);
    tracing::info!(rest = ?fitted, "rest gate");
    fitted
}

/// The placement gate of a stage trained on `train`: the object its segments move first,
/// placed as at their last frames (none when the config has it off).
fn stage_placement(train: &[Segment], cfg: &TrainConfig) -> Option<PlacementGate> {
    if !cfg.placement.enabled {
        return None;
    }
    let object = approach::moved_first(train, cfg.approach.onset)?;
    let ends = train
        .iter()
        .map(|s| s.episode.frames[s.end].objects.as_slice());
    let fitted = PlacementGate::fit(ends, &object, &cfg.placement);
    tracing::info!(placement = ?fitted, "placement gate");
    fitted
}

impl Stage<'_, '_> {
    fn params(&self, distance_scale: f32, goal_threshold: f32, rule: &str) -> RewardParams {
        RewardParams {
            distance_scale,
            beta: self.cfg.beta,
            goal_threshold,
            threshold_rule: rule.into(),
            goal_fraction: self.cfg.classifier.goal_fraction,
            approach: self.approach.clone(),
            rest: self.rest,
            placement: self.placement.clone(),
        }
    }

    fn model(
        &self,
        encoder: &GraphEncoder,
        params: RewardParams,
        goal: Vec<f32>,
        classifier: GoalClassifier,
    ) -> RewardModel {
        let (spec, activity) = (self.spec.clone(), self.cfg.activity);
        let (encoder, inf) = (encoder.clone(), device::inference());
        RewardModel::new(spec, activity, params, goal, encoder, classifier, inf)
    }
}

/// One trained stage model (the full task, or one subtask).
struct Fitted {
    encoder: GraphEncoder,
    head: GoalHead,
    params: RewardParams,
    report: TrainReport,
}

fn classifier_config(cfg: &TrainConfig) -> GoalClassifierConfig {
    GoalClassifierConfig::new(cfg.encoder.embedding).with_hidden(cfg.classifier.hidden)
}

/// Trains the encoder (TCC + reconstruction) on the stage's segments, then the goal
/// embedding, scale, classifier and `τ_c`. Activity always runs over the whole episode,
/// as on the server.
fn fit_stage(stage: &Stage, rng: &mut ChaCha8Rng) -> Fitted {
    let (started, cfg) = (Instant::now(), stage.cfg);
    let trained = train_encoder(stage, rng);
    // --- goal embedding and scale on the frozen encoder ---
    let cls_cfg = classifier_config(cfg);
    let inf = device::inference();
    let probe_params = stage.params(1.0, 1.0, "");
    let zeros = vec![0.0; cfg.encoder.embedding];
    let probe = stage.model(&trained.encoder, probe_params, zeros, cls_cfg.init(&inf));
    let train_z = segment_embeddings(&probe, stage.train);
    let (goal, distance_scale) = goal_and_scale(&train_z);
    // --- goal classifier on frozen embeddings ---
    let examples = classifier_examples(&probe, stage, &train_z, rng);
    let classifier = train_classifier(&examples, cfg, &cls_cfg, rng);
    let params = stage.params(distance_scale, 1.0, "");
    let scorer = stage.model(&trained.encoder, params, goal.clone(), classifier.clone());
    // --- τ_c on held-out segments (and failures as negatives) ---
    let (held_out, rule_set) = if stage.val.is_empty() {
        (stage.train, "training segments")
    } else {
        (stage.val, "validation segments")
    };
    let select = segment_scores(&scorer, held_out);
    let tau = select_threshold(&scorer, &select, rule_set, stage, held_out, rng);
    let final_params = stage.params(distance_scale, tau.value, &tau.rule);
    let scorer = stage.model(
        &trained.encoder,
        final_params.clone(),
        goal.clone(),
        classifier.clone(),
    );
    // --- validation metrics with the final threshold ---
    let measured = Measured {
        encoder: &trained,
        train_z: &train_z,
        goal: &goal,
        started,
    };
    let report = stage_report(stage, &scorer, measured);
    tracing::info!(stage = stage.label, rho = ?report.rho, val_spearman = ?report.validation_spearman_mean, goal = ?report.goal_validation, goal_threshold = tau.value, seconds = report.total_seconds, "trained");
    Fitted {
        head: goal_head(classifier, &goal, &inf),
        encoder: trained.encoder,
        params: final_params,
        report,
    }
}

/// A fitted stage as a reward model on the inference device.
fn fitted_model(spec: &SceneSpec, cfg: &TrainConfig, f: &Fitted) -> RewardModel {
    RewardModel::new(
        spec.clone(),
        cfg.activity,
        f.params.clone(),
        fitted_goal(f),
        f.encoder.clone(),
        f.head.classifier.clone(),
        device::inference(),
    )
}

/// The seeded split and the full-task model fitted on it (the RNG continues from there).
struct FullFit<'a> {
    split: Split<'a>,
    rng: ChaCha8Rng,
    full: Fitted,
}

/// Where [`train`] and [`train_model`] both start: the split, then the full-task stage.
fn fit_full<'a>(
    dataset: &'a Dataset,
    cfg: &TrainConfig,
    label: &str,
    progress: bool,
) -> Result<FullFit<'a>, TrainError> {
    let (split, mut rng) = split(dataset, cfg)?;
    let whole = |eps: &[&'a Episode]| -> Vec<Segment<'a>> {
        eps.iter().map(|e| Segment::whole(e)).collect()
    };
    let (train_whole, val_whole) = (whole(&split.train), whole(&split.val));
    let stage = Stage {
        label,
        train: &train_whole,
        val: &val_whole,
        failures: &split.failures,
        classifier_failures: &split.classifier_failures,
        spec: &split.spec,
        cfg,
        steps: cfg.steps,
        negative_fraction: cfg.classifier.negative_fraction,
        progress,
        approach: stage_approach(&train_whole, &split.spec, cfg),
        rest: stage_rest(&train_whole, cfg),
        placement: stage_placement(&train_whole, cfg),
    };
    let full = fit_stage(&stage, &mut rng);
    Ok(FullFit { split, rng, full })
}

/// Trains the full-task model exactly as [`train`] does (same split, RNG stream and
/// stages), without subtasks and without writing a bundle: the in-memory model holds the
/// bytes the bundle would. `label` names the progress bar and log lines.
pub fn train_model(
    dataset: &Dataset,
    cfg: &TrainConfig,
    label: &str,
    progress: bool,
) -> Result<(RewardModel, TrainReport), TrainError> {
    let FullFit { split, full, .. } = fit_full(dataset, cfg, label, progress)?;
    Ok((fitted_model(&split.spec, cfg, &full), full.report))
}

/// Trains a task model on `dataset` and writes `out/<version>/` (with one model per
/// discovered subtask when `cfg.subtasks` is `auto`).
pub fn train(
    dataset: &Dataset,
    task: &str,
    out: &Path,
    cfg: &TrainConfig,
    progress: bool,
) -> Result<TrainOutcome, TrainError> {
    let started = Instant::now();
    // The centre filter is the served model's: every part of training (encoder, goal,
    // classifier, τ_c, discovery) reads the detections as they are, so the noise
    // augmentation is the raw detector's; the bundle records the filter on.
    let raw = TrainConfig {
        activity: ActivityConfig {
            filter_frames: 0,
            ..cfg.activity
        },
        ..cfg.clone()
    };
    let FullFit {
        split,
        mut rng,
        full,
    } = fit_full(dataset, &raw, "full", progress)?;
    let (discovery, subtask_fits) = if cfg.subtasks == SubtaskMode::Auto {
        let s = fit_subtasks(&split, &full, &raw, &mut rng, progress);
        (Some(s.record), s.fits)
    } else {
        (None, Vec::new())
    };
    let mut report = full.report.clone();
    report.total_seconds = started.elapsed().as_secs_f64();
    let run = TrainedRun {
        task,
        split: &split,
        cfg,
        full: &full,
        subtasks: &subtask_fits,
        discovery: discovery.clone(),
        total_seconds: report.total_seconds,
    };
    let bundle_dir = write_bundle(out, run)?;
    Ok(TrainOutcome {
        bundle_dir,
        report,
        discovery,
        subtask_reports: subtask_fits.into_iter().map(|f| f.report).collect(),
    })
}

/// Discovered subtasks: the record for the manifest and one model per subtask (none when
/// fewer than two were found).
struct Subtasks {
    record: DiscoveryRecord,
    fits: Vec<Fitted>,
}

/// Discovers subtasks on the full-task model (ours and the UVD baseline for comparison)
/// and trains one model per subtask on the demos' segments.
fn fit_subtasks(
    split: &Split,
    full: &Fitted,
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
    progress: bool,
) -> Subtasks {
    let full_model = fitted_model(&split.spec, cfg, full);
    let mut result = discovery::run(
        &full_model,
        &split.train,
        &Method::Gordon(cfg.discovery.clone()),
    );
    let uvd = discovery::run(
        &full_model,
        &split.train,
        &Method::Uvd(UvdConfig::default()),
    );
    let m = result.subtasks;
    tracing::info!(subtasks = m, quality = ?result.quality, uvd_subtasks = uvd.subtasks, uvd_quality = ?uvd.quality, "discovered subtasks");
    let fits = if m >= 2 {
        fit_subtask_models(split, &full_model, &result, cfg, rng, progress)
    } else {
        Vec::new()
    };
    result
        .demos
        .extend(val_seg_or_empty(m, &full_model, &split.val, cfg));
    Subtasks {
        record: DiscoveryRecord {
            config: cfg.discovery.clone(),
            result,
            uvd: Some(uvd),
        },
        fits,
    }
}

/// Each demo's `m` segments from its discovered boundaries.
fn cut<'a>(eps: &[&'a Episode], demos: &[DemoSegmentation], m: usize) -> Vec<Vec<Segment<'a>>> {
    eps.iter()
        .zip(demos)
        .map(|(e, d)| segments(e, &d.boundary_frames, m))
        .collect()
}

/// One model per discovered subtask, on the training and validation demos' segments.
fn fit_subtask_models(
    split: &Split,
    full_model: &RewardModel,
    found: &Discovery,
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
    progress: bool,
) -> Vec<Fitted> {
    let m = found.subtasks;
    let val_seg = discovery::run_with_count(full_model, &split.val, &cfg.discovery, m);
    let train_cuts = cut(&split.train, &found.demos, m);
    let val_cuts = cut(&split.val, &val_seg.demos, m);
    (0..m)
        .map(|k| {
            let tr: Vec<Segment> = train_cuts.iter().map(|c| c[k]).collect();
            let va: Vec<Segment> = val_cuts.iter().map(|c| c[k]).collect();
            let label = format!("subtask-{k}");
            // Failures may legitimately complete early subtasks: not negatives there. The
            // last subtask's goal is the task's, which no failure reaches: without them its
            // classifier only ever saw segment starts as negatives, and fired on cubes
            // lifted, hovering or put down beside the target (StackCube, BENCHMARKS).
            let last = k + 1 == m;
            let stage = Stage {
                label: &label,
                train: &tr,
                val: &va,
                failures: if last { &split.failures } else { &[] },
                classifier_failures: if last {
                    &split.classifier_failures
                } else {
                    &[]
                },
                spec: &split.spec,
                cfg,
                steps: cfg.subtask_steps.unwrap_or(cfg.steps),
                negative_fraction: cfg.classifier.negative_fraction,
                progress,
                approach: stage_approach(&tr, &split.spec, cfg),
                rest: stage_rest(&tr, cfg),
                placement: stage_placement(&tr, cfg),
            };
            fit_stage(&stage, rng)
        })
        .collect()
}

/// Validation demos' segmentations are recorded too (not used for the consensus M).
fn val_seg_or_empty(
    m: usize,
    model: &RewardModel,
    val: &[&Episode],
    cfg: &TrainConfig,
) -> Vec<DemoSegmentation> {
    if val.is_empty() {
        vec![]
    } else {
        discovery::run_with_count(model, val, &cfg.discovery, m).demos
    }
}

/// Everything a bundle records about a finished training run.
struct TrainedRun<'r, 'a> {
    task: &'r str,
    split: &'r Split<'a>,
    cfg: &'r TrainConfig,
    full: &'r Fitted,
    subtasks: &'r [Fitted],
    discovery: Option<DiscoveryRecord>,
    total_seconds: f64,
}

fn manifest(run: TrainedRun) -> Manifest {
    let TrainedRun {
        split, cfg, full, ..
    } = run;
    let report = &full.report;
    let subtasks: Vec<SubtaskManifest> = run
        .subtasks
        .iter()
        .enumerate()
        .map(|(k, f)| SubtaskManifest {
            index: k,
            name: format!("subtask-{k}"),
            dir: format!("subtask-{k}"),
            reward: f.params.clone(),
            training: json!({ "metrics": &f.report }),
        })
        .collect();
    Manifest {
        format_version: FORMAT_VERSION,
        task: run.task.to_string(),
        version: String::new(),
        scene: split.spec.clone(),
        activity: cfg.activity,
        encoder: encoder_config(&split.spec, cfg),
        classifier: classifier_config(cfg),
        reward: full.params.clone(),
        subtasks,
        discovery: run.discovery,
        progression: Progression::default(),
        training: json!({
            "seed": cfg.seed,
            "config": cfg,
            "total_seconds": run.total_seconds,
            "data": {"train_demos": report.train_demos, "validation_demos": report.validation_demos, "failures": report.failures,
                     "train_episode_ids": split.train.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(),
                     "validation_episode_ids": split.val.iter().map(|e| e.id.as_str()).collect::<Vec<_>>()},
            "metrics": report,
        }),
        files: Default::default(),
    }
}

fn weights(f: &Fitted) -> StageWeights<'_> {
    StageWeights {
        encoder: &f.encoder,
        head: &f.head,
    }
}

/// Writes the run's bundle under `out`; returns its version directory.
fn write_bundle(out: &Path, run: TrainedRun) -> Result<PathBuf, TrainError> {
    let (full, stages): (_, Vec<StageWeights>) = (
        weights(run.full),
        run.subtasks.iter().map(weights).collect(),
    );
    Ok(Bundle::write(out, manifest(run), full, &stages)?)
}

/// The `m` segments of a demo from its boundary frames: `[0, b_0], [b_0, b_1], …, [b_{M−2}, T−1]`.
/// A demo with fewer than `m − 1` significant increases of its own gets the missing
/// boundaries at evenly spaced times (`k/m`), so every demo has a segment for every subtask.
fn segments<'a>(ep: &'a Episode, boundaries: &[usize], m: usize) -> Vec<Segment<'a>> {
    let last = ep.len().saturating_sub(2).max(1);
    let mut bs: Vec<usize> = boundaries.iter().map(|&b| b.clamp(1, last)).collect();
    if bs.len() + 1 < m {
        tracing::warn!(episode = %ep.id, found = bs.len(), needed = m - 1, "demo has fewer boundaries than subtasks: the missing ones are evenly spaced");
        for k in 1..m {
            if bs.len() + 1 >= m {
                break;
            }
            let b = (k * (ep.len() - 1) / m).clamp(1, last);
            if !bs.contains(&b) {
                bs.push(b);
            }
        }
        bs.sort_unstable();
    }
    bs.truncate(m.saturating_sub(1));
    let mut cuts = vec![0];
    cuts.extend(bs);
    cuts.push(ep.len() - 1);
    cuts.windows(2)
        .map(|w| Segment {
            episode: ep,
            start: w[0],
            end: w[1].max(w[0] + 1),
        })
        .collect()
}

#[cfg(test)]
mod segment_tests {
    use super::*;
    use crate::dataset::DatasetFrame;

    fn episode(n: usize) -> Episode {
        let frames = (0..n)
            .map(|i| DatasetFrame {
                episode: "e".into(),
                step: i as u64,
                objects: vec![],
                stages: Default::default(),
                success: None,
            })
            .collect();
        Episode {
            id: "e".into(),
            source: Default::default(),
            frames,
            success: true,
        }
    }

    #[test]
    fn every_demo_gets_one_segment_per_subtask() {
        let ep = episode(100);
        let cut = |b: &[usize], m| {
            segments(&ep, b, m)
                .iter()
                .map(|s| (s.start, s.end))
                .collect::<Vec<_>>()
        };
        assert_eq!(cut(&[40, 70], 3), vec![(0, 40), (40, 70), (70, 99)]);
        // One boundary short: the missing one is evenly spaced.
        assert_eq!(cut(&[40], 3).len(), 3);
        assert_eq!(cut(&[], 3), vec![(0, 33), (33, 66), (66, 99)]);
        // More than needed: the first m − 1 are kept (discovery sorts them by time).
        assert_eq!(cut(&[20, 40, 70], 3).len(), 3);
    }
}

#[cfg(test)]
mod rest_tests {
    use super::*;
    use crate::dataset::{DatasetFrame, ObjectBox};

    /// An episode whose one node moves `steps[t]` at frame `t`.
    fn episode(id: &str, steps: &[f32]) -> Episode {
        let mut x = 0.0;
        let frames = steps
            .iter()
            .enumerate()
            .map(|(t, dx)| {
                x += dx;
                DatasetFrame {
                    episode: id.into(),
                    step: t as u64,
                    objects: vec![ObjectBox {
                        id: "arm".into(),
                        class: "link".into(),
                        robot: true,
                        center: vec![x, 0.0, 0.0],
                        half_extents: vec![0.05; 3],
                        orientation: vec![],
                    }],
                    stages: Default::default(),
                    success: None,
                }
            })
            .collect();
        Episode {
            id: id.into(),
            source: "mem".into(),
            frames,
            success: true,
        }
    }

    #[test]
    fn the_rest_gate_is_fitted_on_each_segments_last_frames_only_when_enabled() {
        let (a, b) = (
            episode("a", &[0.0, 0.01, 0.004, 0.002, 0.001, 0.0]),
            episode("b", &[0.0, 0.02, 0.02, 0.003, 0.02]),
        );
        // b's segment ends at frame 3: the last three frames moved 0.02, 0.02, 0.003.
        let segs = [
            Segment::whole(&a),
            Segment {
                episode: &b,
                start: 0,
                end: 3,
            },
        ];
        let mut cfg = TrainConfig::default();
        assert_eq!(stage_rest(&segs, &cfg), None, "off by default");
        cfg.rest.enabled = true;
        cfg.rest.margin = 1.5;
        let g = stage_rest(&segs[..1], &cfg).unwrap();
        assert!((g.threshold - 1.5 * 0.002).abs() < 1e-7, "{g:?}");
        let g = stage_rest(&segs, &cfg).unwrap();
        assert!((g.threshold - 1.5 * 0.02).abs() < 1e-7, "{g:?}");
    }
}
