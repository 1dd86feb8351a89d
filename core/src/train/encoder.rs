//! The encoder training loop: TCC + reconstruction on sampled frames of the training
//! segments, with optional detection-noise augmentation (DESIGN 2.4).

use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::index;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::classifier::{detection_noise, displaced_goals, raised_goals, Negative};
use super::progress::{
    embedding_distance, segments_progress, DisplacedRows, ProgressPairs, SegmentProgress,
};
use super::{Segment, Stage};
use crate::augment::noisy_frames;
use crate::bundle::reload_into;
use crate::config::{AugmentSettings, TrainConfig};
use crate::dataset::{Episode, ObjectBox};
use crate::device;
use crate::loss::{reconstruction_loss, tcc_loss, ReconTargets};
use crate::model::{
    GraphEncoder, GraphEncoderConfig, GraphInput, ReconstructionDecoder,
    ReconstructionDecoderConfig,
};
use crate::noise::DetectionNoise;
use crate::scene::{GraphBatch, SceneSpec};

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
    /// The displaced-goal term (`augment.encoder_displaced`), when on; not in `loss`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub displaced: Option<f32>,
    /// The progress-ordering term (`augment.encoder_progress`), when on; not in `loss`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub progress: Option<f32>,
    /// The raised-goal term (`augment.encoder_raised`), when on; not in `loss`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub raised: Option<f32>,
}

/// The trained encoder (on the inference device, the bytes the bundle will hold) and what
/// its training logged.
pub(super) struct TrainedEncoder {
    pub encoder: GraphEncoder,
    pub losses: Vec<LossLog>,
    pub seconds: f64,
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
    let mut graphs = training_batch(spec, cfg);
    graphs.push_trajectory(spec, cfg.activity, frames);
    graphs
}

/// Detection noise for one augmented view of a demo, or `None` (drawn from the training
/// RNG only when augmentation is on, so configs without it keep their RNG stream).
fn augment_noise(aug: &AugmentSettings, rng: &mut ChaCha8Rng) -> Option<DetectionNoise> {
    if aug.noise_probability <= 0.0 || rng.random::<f32>() >= aug.noise_probability {
        return None;
    }
    Some(detection_noise(aug, rng))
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

pub(super) fn encoder_config(spec: &SceneSpec, cfg: &TrainConfig) -> GraphEncoderConfig {
    GraphEncoderConfig::new(spec.classes.len().max(1), spec.box_dim)
        .with_layers(cfg.encoder.layers)
        .with_hidden(cfg.encoder.hidden)
        .with_heads(cfg.encoder.heads)
        .with_class_embedding(cfg.encoder.class_embedding)
        .with_embedding(cfg.encoder.embedding)
        .with_edge_features(spec.edge_width())
}

/// A fresh encoder and reconstruction decoder for the task's scene.
fn pretrainer(spec: &SceneSpec, cfg: &TrainConfig, dev: &Device) -> Pretrainer {
    let dec_cfg = ReconstructionDecoderConfig::new(
        spec.slots.len().max(1),
        cfg.encoder.hidden,
        cfg.encoder.heads,
        spec.box_dim,
        spec.classes.len().max(1),
    );
    Pretrainer {
        encoder: encoder_config(spec, cfg).init(dev),
        decoder: dec_cfg.init(dev),
    }
}

/// The sampled frames of one step (in `batch`) and what the loss needs besides them.
#[derive(Default)]
struct StepTargets {
    /// Normalised time of each sampled frame in its segment.
    times: Vec<f32>,
    boxes: Vec<f32>,
    classes: Vec<i64>,
    present: Vec<f32>,
}

/// The training segments with their prepared graphs, and the batch shape.
struct Sampler<'s, 'a> {
    prepared: Vec<(Prepared, &'s Segment<'a>)>,
    lens: Vec<usize>,
    /// Demos per batch and frames per demo.
    b: usize,
    f: usize,
}

impl<'s, 'a> Sampler<'s, 'a> {
    fn new(stage: &'s Stage<'s, 'a>) -> Self {
        let prepared: Vec<(Prepared, &Segment)> = stage
            .train
            .iter()
            .map(|s| (Prepared::new(s.episode, stage.spec, stage.cfg), s))
            .collect();
        let lens = prepared.iter().map(|(_, seg)| seg.len()).collect();
        let b = stage.cfg.batch_demos.min(prepared.len());
        Self {
            prepared,
            lens,
            b,
            f: stage.cfg.frames_per_demo,
        }
    }

    /// Samples one step's frames into `batch` (cleared first), each demo through fresh
    /// augmentation noise or clean.
    fn sample(&self, stage: &Stage, batch: &mut GraphBatch, rng: &mut ChaCha8Rng) -> StepTargets {
        let (spec, cfg) = (stage.spec, stage.cfg);
        let (s, g) = (spec.slots.len().max(1), spec.geometry_width());
        batch.clear();
        let mut t = StepTargets {
            times: Vec::with_capacity(self.b * self.f),
            ..StepTargets::default()
        };
        for (demo, idx) in sample_batch(rng, &self.lens, self.b, self.f) {
            let (p, seg) = &self.prepared[demo];
            let len = seg.len();
            let noisy = augmented_graphs(seg.episode, spec, cfg, rng);
            let graphs = noisy.as_ref().unwrap_or(&p.graphs);
            for &k in &idx {
                let i = seg.start + k;
                batch.extend_from(graphs, i);
                t.times.push(k as f32 / len as f32);
                t.boxes
                    .extend_from_slice(&p.target_boxes[i * s * g..(i + 1) * s * g]);
                t.classes
                    .extend_from_slice(&p.target_classes[i * s..(i + 1) * s]);
                t.present.extend_from_slice(&p.present[i * s..(i + 1) * s]);
            }
        }
        t
    }
}

/// Goal frames of the training segments, edited copies of them (one manipulated object
/// moved elsewhere, `augment::displaced`, or raised in place, `augment::raised`) and the
/// segments' first frames, row for row; `batch` holds each step's picks; `per_step` rows
/// a step.
struct DisplacedGoals {
    goals: GraphBatch,
    displaced: GraphBatch,
    starts: GraphBatch,
    batch: GraphBatch,
    per_step: usize,
}

impl DisplacedGoals {
    /// The displaced-goal hinge: `None` when the term is off (then no RNG draw) or no
    /// segment moved an object.
    fn displaced(stage: &Stage, sampler: &Sampler, rng: &mut ChaCha8Rng) -> Option<Self> {
        let cfg = stage.cfg;
        let k = cfg.augment.encoder_displaced;
        (k > 0).then(|| Self::new(stage, sampler, k, displaced_goals(stage.train, cfg, rng)))?
    }

    /// The raised-goal hinge (`augment.encoder_raised` rows a step, from
    /// `augment.raised_copies` copies): what the demos never vary (PushCube's cube always
    /// on the table) TCC and reconstruction need not encode, so a cube held above the
    /// disc embeds as the goal unless this term says otherwise.
    fn raised(stage: &Stage, sampler: &Sampler, rng: &mut ChaCha8Rng) -> Option<Self> {
        let cfg = stage.cfg;
        let k = cfg.augment.encoder_raised;
        (k > 0).then(|| Self::new(stage, sampler, k, raised_goals(stage.train, cfg, rng)))?
    }

    fn new(
        stage: &Stage,
        sampler: &Sampler,
        per_step: usize,
        copies: Vec<(usize, Negative)>,
    ) -> Option<Self> {
        let (spec, cfg) = (stage.spec, stage.cfg);
        let mut pool = Self {
            goals: training_batch(spec, cfg),
            displaced: training_batch(spec, cfg),
            starts: training_batch(spec, cfg),
            batch: training_batch(spec, cfg),
            per_step,
        };
        for (k, (frames, _)) in copies {
            let (p, seg) = &sampler.prepared[k];
            let views: Vec<&[ObjectBox]> = frames.iter().map(Vec::as_slice).collect();
            pool.displaced
                .extend_from(&trajectory_graphs(&views, spec, cfg), seg.end);
            pool.goals.extend_from(&p.graphs, seg.end);
            pool.starts.extend_from(&p.graphs, seg.start);
        }
        (pool.goals.len > 0).then_some(pool)
    }

    /// Hinge on embedding distances: an edited goal at least `margin` × the start's
    /// distance from its goal frame (the start distance is a unit, not trained).
    fn loss(
        &mut self,
        model: &Pretrainer,
        cfg: &TrainConfig,
        rng: &mut ChaCha8Rng,
        dev: &Device,
    ) -> Tensor<1> {
        let picks: Vec<usize> = (0..self.per_step)
            .map(|_| rng.random_range(0..self.goals.len))
            .collect();
        self.batch.clear();
        for rows in [&self.goals, &self.displaced, &self.starts] {
            for &i in &picks {
                self.batch.extend_from(rows, i);
            }
        }
        let z = model
            .encoder
            .forward(GraphInput::from_batch(&self.batch, dev))
            .embedding;
        let [goal, moved, start]: [Tensor<2>; 3] = z.chunk(3, 0).try_into().expect("3 chunks");
        let dist = embedding_distance;
        let unit = dist(start, goal.clone()).detach();
        (unit.mul_scalar(cfg.augment.encoder_margin) - dist(moved, goal))
            .clamp_min(0.0)
            .mean()
    }
}

/// Displaced goal frames with their progress, for the progress ordering
/// (`augment.progress_displaced` copies per segment; `None` when 0, then no RNG draw).
fn displaced_rows(
    stage: &Stage,
    progress: &[Option<SegmentProgress>],
    rng: &mut ChaCha8Rng,
) -> Option<DisplacedRows> {
    let (spec, cfg) = (stage.spec, stage.cfg);
    if cfg.augment.encoder_progress == 0 || cfg.augment.progress_displaced == 0 {
        return None;
    }
    let copies = TrainConfig {
        augment: AugmentSettings {
            displaced_copies: cfg.augment.progress_displaced,
            ..cfg.augment.clone()
        },
        ..cfg.clone()
    };
    let mut rows = DisplacedRows {
        graphs: training_batch(spec, cfg),
        segment: vec![],
        progress: vec![],
    };
    for (k, (frames, _)) in displaced_goals(stage.train, &copies, rng) {
        let seg = &stage.train[k];
        let Some(progress) = &progress[k] else {
            continue;
        };
        let views: Vec<&[ObjectBox]> = frames.iter().map(Vec::as_slice).collect();
        rows.graphs
            .extend_from(&trajectory_graphs(&views, spec, cfg), seg.end);
        rows.segment.push(k);
        rows.progress
            .push(progress.of_goal_copy(seg, &frames[seg.end]));
    }
    Some(rows)
}

/// Number of loss terms a step reports: total, TCC, reconstruction and its four parts.
const LOSS_TERMS: usize = 7;

/// One step's loss (to back-propagate) and its terms as numbers.
fn step_loss(
    model: &Pretrainer,
    batch: &GraphBatch,
    t: StepTargets,
    stage: &Stage,
    shape: (usize, usize),
    dev: &Device,
) -> (Tensor<1>, Vec<f32>) {
    let (cfg, spec) = (stage.cfg, stage.spec);
    let ((b, f), (s, g)) = (shape, (spec.slots.len().max(1), spec.geometry_width()));
    let input = GraphInput::from_batch(batch, dev);
    let node_mask = input.node_mask.clone();
    let enc = model.encoder.forward(input);
    let z = enc.embedding.clone().reshape([b, f, cfg.encoder.embedding]);
    let times = Tensor::<2>::from_data(TensorData::new(t.times, [b, f]), dev);
    let l_tcc = tcc_loss(z, times, cfg.temperature, cfg.tcc);
    let rec = model.decoder.forward(&enc, node_mask);
    let targets = ReconTargets {
        boxes: Tensor::from_data(TensorData::new(t.boxes, [b * f, s, g]), dev),
        classes: Tensor::<2, Int>::from_data(TensorData::new(t.classes, [b * f, s]), dev),
        present: Tensor::from_data(TensorData::new(t.present, [b * f, s]), dev),
    };
    let (l_rec, parts) = reconstruction_loss(&rec, &targets, spec.box_dim, cfg.recon);
    let loss = l_tcc.clone() + l_rec.clone().mul_scalar(cfg.lambda_rec);
    let [p0, p1, p2, p3] = parts;
    let scalars: Vec<f32> = Tensor::cat(vec![loss.clone(), l_tcc, l_rec, p0, p1, p2, p3], 0)
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 losses");
    debug_assert_eq!(scalars.len(), LOSS_TERMS);
    (loss, scalars)
}

/// Sums of the loss terms since the last log line.
#[derive(Default)]
struct LossMeans {
    sum: [f32; LOSS_TERMS],
    displaced: Option<f32>,
    progress: Option<f32>,
    raised: Option<f32>,
    n: usize,
}

impl LossMeans {
    /// `terms`: the displaced-goal, progress and raised-goal terms, those that are on.
    fn add(&mut self, scalars: &[f32], terms: [Option<f32>; 3]) {
        for (a, v) in self.sum.iter_mut().zip(scalars) {
            *a += v;
        }
        let means = [&mut self.displaced, &mut self.progress, &mut self.raised];
        for (mean, term) in means.into_iter().zip(terms) {
            if let Some(d) = term {
                *mean.get_or_insert(0.0) += d;
            }
        }
        self.n += 1;
    }

    /// The means since the last call, as step `step`'s log entry; starts over.
    fn take(&mut self, step: usize) -> LossLog {
        let m = |i: usize| self.sum[i] / self.n as f32;
        let log = LossLog {
            step,
            loss: m(0),
            tcc: m(1),
            rec: m(2),
            l1: m(3),
            centroid: m(4),
            giou: m(5),
            cls: m(6),
            displaced: self.displaced.map(|d| d / self.n as f32),
            progress: self.progress.map(|d| d / self.n as f32),
            raised: self.raised.map(|d| d / self.n as f32),
        };
        *self = Self::default();
        log
    }
}

fn report_losses(label: &str, log: &LossLog, bar: &ProgressBar) {
    tracing::info!(
        stage = label,
        step = log.step,
        loss = log.loss,
        tcc = log.tcc,
        rec = log.rec,
        l1 = log.l1,
        centroid = log.centroid,
        giou = log.giou,
        cls = log.cls,
        displaced = log.displaced,
        progress = log.progress,
        raised = log.raised,
        "train"
    );
    bar.set_message(format!(
        "loss {:.4} (tcc {:.4}, rec {:.4})",
        log.loss, log.tcc, log.rec
    ));
}

/// Trains the encoder (TCC + reconstruction, plus the displaced-goal hinge when
/// `augment.encoder_displaced` > 0, the progress ordering when `encoder_progress` > 0 and
/// the raised-goal hinge when `encoder_raised` > 0) on the stage's segments for `stage.steps` steps. Activity always runs over the whole episode, as on the server.
pub(super) fn train_encoder(stage: &Stage, rng: &mut ChaCha8Rng) -> TrainedEncoder {
    let started = Instant::now();
    let (spec, cfg) = (stage.spec, stage.cfg);
    let sampler = Sampler::new(stage);
    let dev = device::training();
    dev.seed(rng.random());
    let mut model = pretrainer(spec, cfg, &dev);
    let mut optim = cfg.adam().init();
    let bar = progress_bar(stage.label, stage.steps, stage.progress);
    let (mut losses, mut means) = (Vec::new(), LossMeans::default());
    let mut batch = training_batch(spec, cfg);
    let mut pool = DisplacedGoals::displaced(stage, &sampler, rng);
    let progress = if cfg.augment.encoder_progress > 0 {
        segments_progress(stage.train, cfg.augment.manipulated_move)
    } else {
        vec![]
    };
    let rows = displaced_rows(stage, &progress, rng);
    let mut pairs = ProgressPairs::new(stage.train, progress, cfg, training_batch(spec, cfg), rows);
    let mut lifted = DisplacedGoals::raised(stage, &sampler, rng);
    let demo_graphs: Vec<&GraphBatch> = sampler.prepared.iter().map(|(p, _)| &p.graphs).collect();
    for step in 1..=stage.steps {
        let targets = sampler.sample(stage, &mut batch, rng);
        let shape = (sampler.b, sampler.f);
        let (mut loss, scalars) = step_loss(&model, &batch, targets, stage, shape, &dev);
        let hinge = pool.as_mut().map(|p| p.loss(&model, cfg, rng, &dev));
        let displaced = hinge.as_ref().map(|d| d.clone().into_scalar());
        if let Some(d) = hinge {
            loss = loss + d.mul_scalar(cfg.augment.encoder_weight);
        }
        let order = pairs
            .as_mut()
            .map(|p| p.loss(&model.encoder, &demo_graphs, cfg, rng, &dev));
        let progress = order.as_ref().map(|d| d.clone().into_scalar());
        if let Some(d) = order {
            loss = loss + d.mul_scalar(cfg.augment.progress_weight);
        }
        let up = lifted.as_mut().map(|p| p.loss(&model, cfg, rng, &dev));
        let raised = up.as_ref().map(|d| d.clone().into_scalar());
        if let Some(d) = up {
            loss = loss + d.mul_scalar(cfg.augment.encoder_weight);
        }
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.learning_rate, model, grads);
        means.add(&scalars, [displaced, progress, raised]);
        if step % cfg.log_every.max(1) == 0 || step == stage.steps {
            let log = means.take(step);
            report_losses(stage.label, &log, &bar);
            losses.push(log);
        }
        bar.inc(1);
    }
    bar.finish();
    let seconds = started.elapsed().as_secs_f64();
    // The frozen encoder: reload the exact bytes the bundle will hold.
    let encoder = reload_into(
        &model.encoder.valid(),
        encoder_config(spec, cfg).init(&device::inference()),
    );
    TrainedEncoder {
        encoder,
        losses,
        seconds,
    }
}
