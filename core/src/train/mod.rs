//! `gordon train`: self-supervised encoder training (TCC + reconstruction), then the goal
//! embedding, distance scale, goal classifier and its threshold, then a bundle
//! (DESIGN 2.4–2.5, 3.3). Deterministic for a seed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::log_sigmoid;
use burn::tensor::{Int, Tensor, TensorData};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::{index, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_json::json;

use crate::activity::EpisodeActivity;
use crate::augment::{displaced, manipulated, noisy_frames, Displacement};
use crate::bundle::{
    goal_head, reload_into, Bundle, BundleError, DiscoveryRecord, Manifest, Progression,
    StageWeights, SubtaskManifest, FORMAT_VERSION,
};
use crate::config::{AugmentSettings, SubtaskMode, TrainConfig};
use crate::dataset::{Dataset, Episode, ObjectBox};
use crate::device;
use crate::discovery::{self, Method, UvdConfig};
use crate::loss::{reconstruction_loss, tcc_loss, ReconTargets};
use crate::metrics::{discrimination, precision_recall, spearman_with_time, PrecisionRecall};
use crate::model::{
    GoalClassifier, GoalClassifierConfig, GraphEncoder, GraphEncoderConfig, GraphInput,
    ReconstructionDecoder, ReconstructionDecoderConfig,
};
use crate::noise::DetectionNoise;
use crate::reward::{FrameScore, RewardModel, RewardParams};
use crate::scene::{GraphBatch, SceneSpec};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("not enough data: {0}")]
    Data(String),
    #[error(transparent)]
    Bundle(#[from] BundleError),
}

/// Encoder and decoder trained together.
#[derive(Module, Debug)]
struct Pretrainer {
    encoder: GraphEncoder,
    decoder: ReconstructionDecoder,
}

/// One demo's graphs and reconstruction targets, computed once.
struct Prepared {
    graphs: GraphBatch,
    /// `[T, S, 2·dim]`, `[T, S]`, `[T, S]`
    target_boxes: Vec<f32>,
    target_classes: Vec<i64>,
    present: Vec<f32>,
}

/// A batch of training graphs: compact (robot nodes left out; a frame has at most one
/// node per slot, since ids are unique in a frame).
fn training_batch(spec: &SceneSpec, cfg: &TrainConfig) -> GraphBatch {
    if cfg.compact_batches {
        GraphBatch::compact(spec, spec.slots.len())
    } else {
        GraphBatch::new(spec)
    }
}

/// Graphs of every frame of a trajectory, with activity over the whole of it.
fn trajectory_graphs(frames: &[&[ObjectBox]], spec: &SceneSpec, cfg: &TrainConfig) -> GraphBatch {
    let activity = EpisodeActivity::for_trajectory(cfg.activity, frames.iter().copied());
    let mut graphs = training_batch(spec, cfg);
    for (objects, active) in frames.iter().zip(&activity) {
        graphs.push(spec, objects, active, cfg.activity.alpha);
    }
    graphs
}

/// Detection noise for one augmented view of a demo, or `None` (drawn from the training
/// RNG only when augmentation is on, so configs without it keep their RNG stream).
fn augment_noise(aug: &AugmentSettings, rng: &mut ChaCha8Rng) -> Option<DetectionNoise> {
    if aug.noise_probability <= 0.0 || rng.random::<f32>() >= aug.noise_probability {
        return None;
    }
    Some(DetectionNoise {
        center_sigma: aug.center_sigma,
        scale_sigma: aug.extent_sigma,
        seed: rng.random(),
    })
}

/// Graphs of `ep` through fresh augmentation noise, or `None` when this view is clean.
fn augmented_graphs(
    ep: &Episode,
    spec: &SceneSpec,
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Option<GraphBatch> {
    let noise = augment_noise(&cfg.augment, rng)?;
    let frames = noisy_frames(ep, &noise);
    let views: Vec<&[ObjectBox]> = frames.iter().map(Vec::as_slice).collect();
    Some(trajectory_graphs(&views, spec, cfg))
}

impl Prepared {
    fn new(ep: &Episode, spec: &SceneSpec, cfg: &TrainConfig) -> Self {
        let frames: Vec<&[_]> = ep.frames.iter().map(|f| f.objects.as_slice()).collect();
        let graphs = trajectory_graphs(&frames, spec, cfg);
        let (s, g) = (spec.slots.len().max(1), spec.geometry_width());
        let (mut target_boxes, mut target_classes, mut present) = (vec![], vec![], vec![]);
        for row in 0..frames.len() {
            let (tb, tc, tp) = (target_boxes.len(), target_classes.len(), present.len());
            target_boxes.resize(tb + s * g, 0.0);
            target_classes.resize(tc + s, 0);
            present.resize(tp + s, 0.0);
            for i in 0..graphs.nodes {
                let node = row * graphs.nodes + i;
                let slot = graphs.slots[node];
                if slot < 0 {
                    continue;
                }
                let slot = slot as usize;
                target_boxes[tb + slot * g..tb + (slot + 1) * g]
                    .copy_from_slice(&graphs.geometry[node * g..(node + 1) * g]);
                target_classes[tc + slot] = graphs.class_ids[node];
                present[tp + slot] = 1.0;
            }
        }
        Self {
            graphs,
            target_boxes,
            target_classes,
            present,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct LossLog {
    pub step: usize,
    pub loss: f32,
    pub tcc: f32,
    pub rec: f32,
    pub l1: f32,
    pub centroid: f32,
    pub giou: f32,
    pub cls: f32,
}

/// What training measured, stored in the manifest.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub train_demos: usize,
    pub validation_demos: usize,
    pub failures: usize,
    pub steps: usize,
    pub encoder_seconds: f64,
    pub seconds_per_step: f64,
    pub total_seconds: f64,
    pub losses: Vec<LossLog>,
    /// ρ = R̄⁺/R̄⁻ of the dense reward on validation demos vs failures.
    pub rho: Option<f64>,
    pub validation_spearman_mean: Option<f64>,
    pub validation_spearman_min: Option<f64>,
    pub train_spearman_mean: f64,
    /// Goal flag on validation: positives = final `q` of each validation demo,
    /// negatives = every other validation frame and every failure frame.
    pub goal_validation: Option<PrecisionRecall>,
    pub goal_threshold: f32,
    pub threshold_rule: String,
    pub distance_scale: f32,
}

pub struct TrainOutcome {
    pub bundle_dir: PathBuf,
    /// The full-task model's report.
    pub report: TrainReport,
    pub discovery: Option<DiscoveryRecord>,
    pub subtask_reports: Vec<TrainReport>,
}

fn goal_frames(len: usize, fraction: f32) -> usize {
    ((fraction * len as f32).ceil() as usize).clamp(1, len)
}

/// The training progress bar (hidden unless `progress`), prefixed `train {label}`.
pub(crate) fn progress_bar(label: &str, steps: usize, progress: bool) -> ProgressBar {
    let bar = if progress {
        ProgressBar::new(steps as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:40} {pos}/{len} steps {msg}",
        )
        .unwrap(),
    );
    bar.set_prefix(format!("train {label}"));
    bar
}

/// One TCC batch: `b` distinct sequences (of lengths `lens`), each with `f` sorted frame
/// indices (without replacement when the sequence is long enough).
pub(crate) fn sample_batch(
    rng: &mut ChaCha8Rng,
    lens: &[usize],
    b: usize,
    f: usize,
) -> Vec<(usize, Vec<usize>)> {
    index::sample(rng, lens.len(), b)
        .into_iter()
        .map(|demo| {
            let len = lens[demo];
            let mut idx: Vec<usize> = if len >= f {
                index::sample(rng, len, f).into_vec()
            } else {
                (0..f).map(|_| rng.random_range(0..len)).collect()
            };
            idx.sort_unstable();
            (demo, idx)
        })
        .collect()
}

/// `s = 1 / mean_k ‖z_k¹ − z_g‖` with `z_g` the mean final embedding (DESIGN 2.5), from
/// each training sequence's embeddings. Returns `(z_g, s)`.
pub fn goal_and_scale(train_z: &[Vec<Vec<f32>>]) -> (Vec<f32>, f32) {
    let d = train_z[0][0].len();
    let mut goal = vec![0.0f32; d];
    for z in train_z {
        for (gv, v) in goal.iter_mut().zip(z.last().unwrap()) {
            *gv += v / train_z.len() as f32;
        }
    }
    let start_dist = train_z.iter().map(|z| l2(&z[0], &goal)).sum::<f32>() / train_z.len() as f32;
    (goal, 1.0 / start_dist.max(1e-6))
}

/// Euclidean distance.
pub fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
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

/// One trained stage model (the full task, or one subtask).
struct Fitted {
    encoder: GraphEncoder,
    head: crate::bundle::GoalHead,
    params: RewardParams,
    report: TrainReport,
}

fn slice<T: Clone>(v: Vec<T>, seg: &Segment) -> Vec<T> {
    v[seg.start..=seg.end].to_vec()
}

/// Trains the encoder (TCC + reconstruction) on segments, then the goal embedding, scale,
/// classifier and `τ_c`. Activity always runs over the whole episode, as on the server.
#[allow(clippy::too_many_arguments)]
fn fit_stage(
    label: &str,
    train: &[Segment],
    val: &[Segment],
    failures: &[&Episode],
    spec: &SceneSpec,
    cfg: &TrainConfig,
    steps: usize,
    negative_fraction: f32,
    rng: &mut ChaCha8Rng,
    progress: bool,
) -> Fitted {
    let started = Instant::now();
    let prepared: Vec<(Prepared, &Segment)> = train
        .iter()
        .map(|s| (Prepared::new(s.episode, spec, cfg), s))
        .collect();
    let dev = device::training();
    dev.seed(rng.random());
    let enc_cfg = encoder_config(spec, cfg);
    let dec_cfg = ReconstructionDecoderConfig::new(
        spec.slots.len().max(1),
        cfg.encoder.hidden,
        cfg.encoder.heads,
        spec.box_dim,
        spec.classes.len().max(1),
    );
    let mut model = Pretrainer {
        encoder: enc_cfg.init(&dev),
        decoder: dec_cfg.init(&dev),
    };
    let mut optim = AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(cfg.weight_decay)))
        .init();
    let b = cfg.batch_demos.min(prepared.len());
    let f = cfg.frames_per_demo;
    let lens: Vec<usize> = prepared.iter().map(|(_, seg)| seg.len()).collect();
    let bar = progress_bar(label, steps, progress);
    let mut losses = Vec::new();
    let mut acc = [0.0f32; 8];
    let mut acc_n = 0usize;
    let mut batch = training_batch(spec, cfg);
    let (s, g) = (spec.slots.len().max(1), spec.geometry_width());
    for step in 1..=steps {
        batch.clear();
        let (mut times, mut tb, mut tc, mut tp) =
            (Vec::with_capacity(b * f), vec![], vec![], vec![]);
        for (demo, idx) in sample_batch(rng, &lens, b, f) {
            let (p, seg) = &prepared[demo];
            let len = seg.len();
            let noisy = augmented_graphs(seg.episode, spec, cfg, rng);
            let graphs = noisy.as_ref().unwrap_or(&p.graphs);
            for &k in &idx {
                let i = seg.start + k;
                batch.extend_from(graphs, i);
                times.push(k as f32 / len as f32);
                tb.extend_from_slice(&p.target_boxes[i * s * g..(i + 1) * s * g]);
                tc.extend_from_slice(&p.target_classes[i * s..(i + 1) * s]);
                tp.extend_from_slice(&p.present[i * s..(i + 1) * s]);
            }
        }
        let input = GraphInput::from_batch(&batch, &dev);
        let node_mask = input.node_mask.clone();
        let enc = model.encoder.forward(input);
        let z = enc.embedding.clone().reshape([b, f, cfg.encoder.embedding]);
        let t = Tensor::<2>::from_data(TensorData::new(times, [b, f]), &dev);
        let l_tcc = tcc_loss(z, t, cfg.temperature, cfg.tcc);
        let rec = model.decoder.forward(&enc, node_mask);
        let targets = ReconTargets {
            boxes: Tensor::from_data(TensorData::new(tb, [b * f, s, g]), &dev),
            classes: Tensor::<2, Int>::from_data(TensorData::new(tc, [b * f, s]), &dev),
            present: Tensor::from_data(TensorData::new(tp, [b * f, s]), &dev),
        };
        let (l_rec, parts) = reconstruction_loss(&rec, &targets, spec.box_dim, cfg.recon);
        let loss = l_tcc.clone() + l_rec.clone().mul_scalar(cfg.lambda_rec);
        let scalars: Vec<f32> = Tensor::cat(
            vec![
                loss.clone(),
                l_tcc,
                l_rec,
                parts[0].clone(),
                parts[1].clone(),
                parts[2].clone(),
                parts[3].clone(),
            ],
            0,
        )
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 losses");
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.learning_rate, model, grads);
        for (a, v) in acc.iter_mut().zip(&scalars) {
            *a += v;
        }
        acc_n += 1;
        if step % cfg.log_every.max(1) == 0 || step == steps {
            let m = |i: usize| acc[i] / acc_n as f32;
            let log = LossLog {
                step,
                loss: m(0),
                tcc: m(1),
                rec: m(2),
                l1: m(3),
                centroid: m(4),
                giou: m(5),
                cls: m(6),
            };
            tracing::info!(
                stage = label,
                step,
                loss = log.loss,
                tcc = log.tcc,
                rec = log.rec,
                l1 = log.l1,
                centroid = log.centroid,
                giou = log.giou,
                cls = log.cls,
                "train"
            );
            bar.set_message(format!(
                "loss {:.4} (tcc {:.4}, rec {:.4})",
                log.loss, log.tcc, log.rec
            ));
            losses.push(log);
            acc = [0.0; 8];
            acc_n = 0;
        }
        bar.inc(1);
    }
    bar.finish();
    let encoder_seconds = started.elapsed().as_secs_f64();

    // --- frozen encoder: reload the exact bytes the bundle will hold ---
    let inf = device::inference();
    let encoder = reload_into(&model.encoder.valid(), enc_cfg.init(&inf));
    let cls_cfg =
        GoalClassifierConfig::new(cfg.encoder.embedding).with_hidden(cfg.classifier.hidden);
    let q = cfg.classifier.goal_fraction;
    let params = |distance_scale, goal_threshold, rule: &str| RewardParams {
        distance_scale,
        beta: cfg.beta,
        goal_threshold,
        threshold_rule: rule.into(),
        goal_fraction: q,
    };
    let probe = RewardModel::new(
        spec.clone(),
        cfg.activity,
        params(1.0, 1.0, ""),
        vec![0.0; cfg.encoder.embedding],
        encoder.clone(),
        cls_cfg.init(&inf),
        inf.clone(),
    );
    let train_z: Vec<Vec<Vec<f32>>> = train
        .iter()
        .map(|s| slice(probe.embed_trajectory(s.episode), s))
        .collect();
    let (goal, distance_scale) = goal_and_scale(&train_z);
    let dist = l2;

    // --- goal classifier on frozen embeddings ---
    let examples = classifier_examples(&probe, train, &train_z, cfg, rng);
    let classifier = train_classifier(&examples, cfg, &cls_cfg, rng);
    let scorer = RewardModel::new(
        spec.clone(),
        cfg.activity,
        params(distance_scale, 1.0, ""),
        goal.clone(),
        encoder.clone(),
        classifier.clone(),
        inf.clone(),
    );

    // --- τ_c on held-out segments (and failures as negatives) ---
    let seg_scores = |m: &RewardModel, segs: &[Segment]| -> Vec<Vec<crate::reward::FrameScore>> {
        segs.iter()
            .map(|s| slice(m.score_episode(s.episode), s))
            .collect()
    };
    let fail_scores = |m: &RewardModel| -> Vec<Vec<FrameScore>> {
        failures.iter().map(|e| m.score_episode(e)).collect()
    };
    let (select, rule_set) = if val.is_empty() {
        (seg_scores(&scorer, train), "training segments")
    } else {
        (seg_scores(&scorer, val), "validation segments")
    };
    let held_out = if val.is_empty() { train } else { val };
    let (neg_max, pos_max) = threshold_bounds(
        &scorer,
        &select,
        failures,
        held_out,
        cfg,
        negative_fraction,
        rng,
    );
    let floor = cfg.classifier.min_threshold;
    let goal_threshold = if neg_max.is_finite() {
        next_up(neg_max).max(floor)
    } else {
        floor
    };
    let threshold_rule = format!(
        "smallest threshold >= {floor} with zero false positives on validation negatives: the first {:.0}% of {rule_set}, every frame of {} failure trajectories, {} displaced-goal copies of each held-out segment{}",
        negative_fraction * 100.0,
        failures.len(),
        cfg.augment.displaced_copies,
        if cfg.augment.classifier_copies > 0 { ", and one detection-noise view of each failure and displaced copy" } else { "" }
    );
    if goal_threshold > pos_max {
        tracing::warn!(stage = label, goal_threshold, pos_max, "no validation goal frame reaches the zero-false-positive threshold: the goal bonus will rarely fire");
    }
    let final_params = params(distance_scale, goal_threshold, &threshold_rule);
    let scorer = RewardModel::new(
        spec.clone(),
        cfg.activity,
        final_params.clone(),
        goal.clone(),
        encoder.clone(),
        classifier.clone(),
        inf.clone(),
    );

    // --- validation metrics with the final threshold ---
    let val_scores = seg_scores(&scorer, val);
    let fails = fail_scores(&scorer);
    let dense = |scores: &[Vec<crate::reward::FrameScore>]| -> Vec<Vec<f64>> {
        scores
            .iter()
            .map(|s| {
                s.iter()
                    .map(|x| -(distance_scale * x.distance) as f64)
                    .collect()
            })
            .collect()
    };
    let rho = discrimination(&dense(&val_scores), &dense(&fails));
    let val_sp: Vec<f64> = dense(&val_scores)
        .iter()
        .map(|r| spearman_with_time(r))
        .collect();
    let train_sp: Vec<f64> = train_z
        .iter()
        .map(|z| spearman_with_time(&z.iter().map(|v| -dist(v, &goal) as f64).collect::<Vec<_>>()))
        .collect();
    let goal_validation = (!val.is_empty()).then(|| {
        let (mut pred, mut actual) = (vec![], vec![]);
        for sc in &val_scores {
            let pos_from = sc.len() - goal_frames(sc.len(), q);
            for (i, x) in sc.iter().enumerate() {
                pred.push(x.goal);
                actual.push(i >= pos_from);
            }
        }
        for x in fails.iter().flatten() {
            pred.push(x.goal);
            actual.push(false);
        }
        precision_recall(&pred, &actual)
    });
    let report = TrainReport {
        train_demos: train.len(),
        validation_demos: val.len(),
        failures: failures.len(),
        steps,
        encoder_seconds,
        seconds_per_step: encoder_seconds / steps as f64,
        total_seconds: started.elapsed().as_secs_f64(),
        losses,
        rho,
        validation_spearman_mean: (!val_sp.is_empty())
            .then(|| val_sp.iter().sum::<f64>() / val_sp.len() as f64),
        validation_spearman_min: val_sp.iter().cloned().reduce(f64::min),
        train_spearman_mean: train_sp.iter().sum::<f64>() / train_sp.len() as f64,
        goal_validation,
        goal_threshold,
        threshold_rule,
        distance_scale,
    };
    tracing::info!(stage = label, rho = ?report.rho, val_spearman = ?report.validation_spearman_mean, goal = ?report.goal_validation, goal_threshold, seconds = report.total_seconds, "trained");
    let head = goal_head(classifier, &goal, &inf);
    Fitted {
        encoder,
        head,
        params: final_params,
        report,
    }
}

fn encoder_config(spec: &SceneSpec, cfg: &TrainConfig) -> GraphEncoderConfig {
    GraphEncoderConfig::new(spec.classes.len().max(1), spec.box_dim)
        .with_layers(cfg.encoder.layers)
        .with_hidden(cfg.encoder.hidden)
        .with_heads(cfg.encoder.heads)
        .with_class_embedding(cfg.encoder.class_embedding)
        .with_embedding(cfg.encoder.embedding)
        .with_edge_features(spec.edge_width())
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

/// The trainer's view of a dataset: the seeded shuffle of successful demos split into
/// training and held-out validation demos, the failures, and the scene spec fitted on
/// every frame (each frame checked against it).
pub(crate) struct Split<'a> {
    pub train: Vec<&'a Episode>,
    pub val: Vec<&'a Episode>,
    pub failures: Vec<&'a Episode>,
    pub spec: SceneSpec,
}

/// Validates `cfg`, seeds the run's RNG with `cfg.seed` and splits `dataset` as the trainer
/// does. The RNG continues into training.
pub(crate) fn split<'a>(
    dataset: &'a Dataset,
    cfg: &TrainConfig,
) -> Result<(Split<'a>, ChaCha8Rng), TrainError> {
    cfg.validate().map_err(TrainError::Config)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut successes: Vec<&Episode> = dataset.successes().filter(|e| e.len() >= 4).collect();
    let failures: Vec<&Episode> = dataset.failures().filter(|e| !e.is_empty()).collect();
    successes.shuffle(&mut rng);
    let n_val = if successes.len() >= 4 {
        ((cfg.validation_fraction * successes.len() as f32).round() as usize)
            .max(usize::from(cfg.validation_fraction > 0.0))
    } else {
        0
    };
    let (val, train): (Vec<&Episode>, Vec<&Episode>) =
        (successes[..n_val].to_vec(), successes[n_val..].to_vec());
    if train.len() < 2 {
        return Err(TrainError::Data(format!(
            "{} successful demos with >= 4 frames; need at least 2 for training",
            train.len()
        )));
    }
    cfg.graph
        .validate(dataset.box_dim)
        .map_err(TrainError::Config)?;
    let spec = SceneSpec::fit(
        dataset.box_dim,
        dataset
            .episodes
            .iter()
            .flat_map(|e| e.frames.iter().map(|f| f.objects.as_slice())),
    )
    .with_graph(cfg.graph);
    tracing::info!(
        train = train.len(),
        validation = val.len(),
        failures = failures.len(),
        classes = spec.classes.len(),
        slots = spec.slots.len(),
        nodes = spec.max_objects,
        "training on {dataset}"
    );
    dataset
        .episodes
        .iter()
        .flat_map(|e| &e.frames)
        .try_for_each(|f| {
            spec.check(&f.objects).map_err(|e| {
                TrainError::Data(format!("episode '{}' step {}: {e}", f.episode, f.step))
            })
        })?;
    Ok((
        Split {
            train,
            val,
            failures,
            spec,
        },
        rng,
    ))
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
    let (
        Split {
            train,
            val,
            failures,
            spec,
        },
        mut rng,
    ) = split(dataset, cfg)?;
    let (train_whole, val_whole): (Vec<Segment>, Vec<Segment>) = (
        train.iter().map(|e| Segment::whole(e)).collect(),
        val.iter().map(|e| Segment::whole(e)).collect(),
    );
    let full = fit_stage(
        label,
        &train_whole,
        &val_whole,
        &failures,
        &spec,
        cfg,
        cfg.steps,
        cfg.classifier.negative_fraction,
        &mut rng,
        progress,
    );
    let model = RewardModel::new(
        spec,
        cfg.activity,
        full.params.clone(),
        full_goal(&full),
        full.encoder,
        full.head.classifier,
        device::inference(),
    );
    Ok((model, full.report))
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
    let (
        Split {
            train,
            val,
            failures,
            spec,
        },
        mut rng,
    ) = split(dataset, cfg)?;

    let (train_whole, val_whole): (Vec<Segment>, Vec<Segment>) = (
        train.iter().map(|e| Segment::whole(e)).collect(),
        val.iter().map(|e| Segment::whole(e)).collect(),
    );
    let full = fit_stage(
        "full",
        &train_whole,
        &val_whole,
        &failures,
        &spec,
        cfg,
        cfg.steps,
        cfg.classifier.negative_fraction,
        &mut rng,
        progress,
    );

    // --- subtask discovery and per-subtask models ---
    let mut discovery_record = None;
    let mut subtask_fits = Vec::new();
    if cfg.subtasks == SubtaskMode::Auto {
        let full_model = RewardModel::new(
            spec.clone(),
            cfg.activity,
            full.params.clone(),
            full_goal(&full),
            full.encoder.clone(),
            full.head.classifier.clone(),
            device::inference(),
        );
        let mut result =
            discovery::run(&full_model, &train, &Method::Gordon(cfg.discovery.clone()));
        let uvd = discovery::run(&full_model, &train, &Method::Uvd(UvdConfig::default()));
        let m = result.subtasks;
        tracing::info!(subtasks = m, quality = ?result.quality, uvd_subtasks = uvd.subtasks, uvd_quality = ?uvd.quality, "discovered subtasks");
        if m >= 2 {
            let val_seg = discovery::run_with_count(&full_model, &val, &cfg.discovery, m);
            let train_cuts: Vec<Vec<Segment>> = train
                .iter()
                .zip(&result.demos)
                .map(|(e, d)| segments(e, &d.boundary_frames, m))
                .collect();
            let val_cuts: Vec<Vec<Segment>> = val
                .iter()
                .zip(&val_seg.demos)
                .map(|(e, d)| segments(e, &d.boundary_frames, m))
                .collect();
            for k in 0..m {
                let tr: Vec<Segment> = train_cuts.iter().map(|c| c[k]).collect();
                let va: Vec<Segment> = val_cuts.iter().map(|c| c[k]).collect();
                // Failures may legitimately complete early subtasks: not negatives here.
                let steps = cfg.subtask_steps.unwrap_or(cfg.steps);
                subtask_fits.push(fit_stage(
                    &format!("subtask-{k}"),
                    &tr,
                    &va,
                    &[],
                    &spec,
                    cfg,
                    steps,
                    cfg.classifier.negative_fraction,
                    &mut rng,
                    progress,
                ));
            }
        }
        result
            .demos
            .extend(val_seg_or_empty(m, &full_model, &val, cfg));
        discovery_record = Some(DiscoveryRecord {
            config: cfg.discovery.clone(),
            result,
            uvd: Some(uvd),
        });
    }

    let mut report = full.report.clone();
    report.total_seconds = started.elapsed().as_secs_f64();
    let subtasks: Vec<SubtaskManifest> = subtask_fits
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
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        task: task.to_string(),
        version: String::new(),
        scene: spec.clone(),
        activity: cfg.activity,
        encoder: encoder_config(&spec, cfg),
        classifier: GoalClassifierConfig::new(cfg.encoder.embedding)
            .with_hidden(cfg.classifier.hidden),
        reward: full.params.clone(),
        subtasks,
        discovery: discovery_record.clone(),
        progression: Progression::default(),
        training: json!({
            "seed": cfg.seed,
            "config": cfg,
            "total_seconds": report.total_seconds,
            "data": {"train_demos": report.train_demos, "validation_demos": report.validation_demos, "failures": report.failures,
                     "train_episode_ids": train.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(),
                     "validation_episode_ids": val.iter().map(|e| e.id.as_str()).collect::<Vec<_>>()},
            "metrics": &full.report,
        }),
        files: Default::default(),
    };
    let stage_weights: Vec<StageWeights> = subtask_fits
        .iter()
        .map(|f| StageWeights {
            encoder: &f.encoder,
            head: &f.head,
        })
        .collect();
    let bundle_dir = Bundle::write(
        out,
        manifest,
        StageWeights {
            encoder: &full.encoder,
            head: &full.head,
        },
        &stage_weights,
    )?;
    Ok(TrainOutcome {
        bundle_dir,
        report,
        discovery: discovery_record,
        subtask_reports: subtask_fits.into_iter().map(|f| f.report).collect(),
    })
}

/// Validation demos' segmentations are recorded too (not used for the consensus M).
fn val_seg_or_empty(
    m: usize,
    model: &RewardModel,
    val: &[&Episode],
    cfg: &TrainConfig,
) -> Vec<discovery::DemoSegmentation> {
    if val.is_empty() {
        vec![]
    } else {
        discovery::run_with_count(model, val, &cfg.discovery, m).demos
    }
}

fn full_goal(f: &Fitted) -> Vec<f32> {
    f.head
        .goal_embedding
        .val()
        .into_data()
        .try_to_vec::<f32>()
        .expect("goal embedding")
}

fn next_up(x: f32) -> f32 {
    if x >= 1.0 {
        1.0
    } else {
        f32::from_bits(if x >= 0.0 { x.to_bits() + 1 } else { 0 })
    }
}

/// Embedded frames and their goal labels.
type Labelled = (Vec<Vec<f32>>, Vec<bool>);

/// The goal classifier's training set: each training segment (its final `q` positive),
/// its noisy copies, and its goal frames with a manipulated object displaced (negatives).
fn classifier_examples(
    probe: &RewardModel,
    train: &[Segment],
    train_z: &[Vec<Vec<f32>>],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<Labelled> {
    let q = cfg.classifier.goal_fraction;
    let labels =
        |len: usize| -> Vec<bool> { (0..len).map(|i| i >= len - goal_frames(len, q)).collect() };
    let mut out: Vec<Labelled> = train_z
        .iter()
        .map(|z| (z.clone(), labels(z.len())))
        .collect();
    let a = &cfg.augment;
    let embed = |frames: &[Vec<ObjectBox>]| {
        probe.embed_frames(&frames.iter().map(Vec::as_slice).collect::<Vec<_>>())
    };
    for _ in 0..a.classifier_copies {
        for seg in train {
            let noise = DetectionNoise {
                center_sigma: a.center_sigma,
                scale_sigma: a.extent_sigma,
                seed: rng.random(),
            };
            let z = slice(embed(&noisy_frames(seg.episode, &noise)), seg);
            out.push((z.clone(), labels(z.len())));
        }
    }
    for (frames, from) in displaced_goals(train, cfg, rng) {
        let z = embed(&frames)[from..].to_vec();
        out.push((z.clone(), vec![false; z.len()]));
    }
    out
}

/// The largest goal probability on τ_c's negatives and on the held-out goal frames:
/// `select`'s segments (negatives before `negative_fraction` of each, positives in the final
/// `q`), every failure frame, displaced copies of the held-out segments' goal frames, and
/// with noise augmentation one noisy view of each failure and displaced copy.
fn threshold_bounds(
    scorer: &RewardModel,
    select: &[Vec<FrameScore>],
    failures: &[&Episode],
    held_out: &[Segment],
    cfg: &TrainConfig,
    negative_fraction: f32,
    rng: &mut ChaCha8Rng,
) -> (f32, f32) {
    let q = cfg.classifier.goal_fraction;
    let (mut neg_max, mut pos_max) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
    for sc in select {
        let len = sc.len();
        let pos_from = len - goal_frames(len, q);
        let neg_until = ((negative_fraction * len as f32).floor() as usize).min(pos_from);
        for (i, x) in sc.iter().enumerate() {
            if i >= pos_from {
                pos_max = pos_max.max(x.goal_prob);
            } else if i < neg_until {
                neg_max = neg_max.max(x.goal_prob);
            }
        }
    }
    // Negative trajectories, and the first frame of each that counts.
    let mut negatives: Vec<(Vec<Vec<ObjectBox>>, usize)> = failures
        .iter()
        .map(|e| (e.frames.iter().map(|f| f.objects.clone()).collect(), 0))
        .collect();
    negatives.extend(displaced_goals(held_out, cfg, rng));
    let a = &cfg.augment;
    let noisy: Vec<(Vec<Vec<ObjectBox>>, usize)> = if a.classifier_copies == 0 {
        vec![]
    } else {
        negatives
            .iter()
            .map(|(frames, from)| {
                let noise = DetectionNoise {
                    center_sigma: a.center_sigma,
                    scale_sigma: a.extent_sigma,
                    seed: rng.random(),
                };
                let mut rng = noise.episode_rng("threshold");
                let views = frames.iter().map(|f| {
                    let mut o = f.clone();
                    noise.perturb(&mut o, &mut rng);
                    o
                });
                (views.collect(), *from)
            })
            .collect()
    };
    for (frames, from) in negatives.iter().chain(&noisy) {
        let views: Vec<&[ObjectBox]> = frames.iter().map(Vec::as_slice).collect();
        for x in &scorer.score_trajectory(&views)[*from..] {
            neg_max = neg_max.max(x.goal_prob);
        }
    }
    (neg_max, pos_max)
}

/// `augment.displaced_copies` displaced-goal trajectories per segment (frames up to the
/// segment's end, and the first displaced frame): its goal frames with one manipulated
/// object moved elsewhere.
fn displaced_goals(
    segs: &[Segment],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<(Vec<Vec<ObjectBox>>, usize)> {
    let a = &cfg.augment;
    let how = Displacement {
        min: a.displace_min,
        max: a.displace_max,
        lift: a.displace_lift,
    };
    let mut out = Vec::new();
    for _ in 0..a.displaced_copies {
        for seg in segs {
            let moved = manipulated(seg.episode, seg.start, seg.end, a.manipulated_move);
            if moved.is_empty() {
                continue;
            }
            let id = &moved[rng.random_range(0..moved.len())];
            let from = seg.end + 1 - goal_frames(seg.len(), cfg.classifier.goal_fraction);
            out.push((displaced(seg.episode, seg.end, from, id, how, rng), from));
        }
    }
    out
}

/// Class-balanced BCE on frozen embeddings.
fn train_classifier(
    examples: &[Labelled],
    cfg: &TrainConfig,
    cls_cfg: &GoalClassifierConfig,
    rng: &mut ChaCha8Rng,
) -> GoalClassifier {
    let dev = device::training();
    dev.seed(rng.random());
    let d = cls_cfg.embedding;
    let (mut xs, mut ys) = (vec![], vec![]);
    for (z, labels) in examples {
        for (v, goal) in z.iter().zip(labels) {
            xs.extend_from_slice(v);
            ys.push(if *goal { 1.0f32 } else { 0.0 });
        }
    }
    let n = ys.len();
    let n_pos = ys.iter().filter(|y| **y > 0.5).count().max(1);
    let n_neg = (n - n_pos).max(1);
    let (w_pos, w_neg) = (
        n as f32 / (2.0 * n_pos as f32),
        n as f32 / (2.0 * n_neg as f32),
    );
    let weights: Vec<f32> = ys
        .iter()
        .map(|y| if *y > 0.5 { w_pos } else { w_neg })
        .collect();
    let x = Tensor::<2>::from_data(TensorData::new(xs, [n, d]), &dev);
    let y = Tensor::<1>::from_data(TensorData::new(ys, [n]), &dev);
    let w = Tensor::<1>::from_data(TensorData::new(weights, [n]), &dev);
    let mut model = cls_cfg.init(&dev);
    let mut optim = AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(cfg.weight_decay)))
        .init();
    for _ in 0..cfg.classifier.steps {
        let logits = model.forward(x.clone());
        let ll = y.clone() * log_sigmoid(logits.clone())
            + y.clone().neg().add_scalar(1.0) * log_sigmoid(logits.neg());
        let loss = (ll * w.clone()).mean().neg();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.classifier.learning_rate, model, grads);
    }
    reload_into(&model.valid(), cls_cfg.init(&device::inference()))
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
