//! Training of the GraphIRL-style baseline (DESIGN 2.8): the encoder of
//! [`crate::model::graphirl`] trained on the same demos as ours (the trainer's own split
//! and RNG stream), with the same TCC loss, batch shape, optimiser, learning rate, steps and
//! seed, but no reconstruction term. Goal embedding = mean final-frame embedding, distance
//! scale by our rule, reward `−s‖z − z_g‖`. Not servable: it lives only for evaluation.

use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::bundle::reload_into;
use crate::config::TrainConfig;
use crate::dataset::{without_robot_flags, Dataset, Episode, ObjectBox};
use crate::device;
use crate::loss::tcc_loss;
use crate::metrics::spearman_with_time;
use crate::model::graphirl::graphirl_batch;
use crate::model::{GraphInput, GraphIrlConfig, GraphIrlEncoder};
use crate::reward::dense_reward;
use crate::scene::{GraphBatch, SceneSpec};
use crate::train::{goal_and_scale, l2, progress_bar, sample_batch, split, TrainError};

/// What GraphIRL training measured.
#[derive(Debug, Clone, Serialize)]
pub struct GraphIrlReport {
    pub train_demos: usize,
    pub steps: usize,
    /// Mean TCC loss per log interval: `(step, loss)`.
    pub losses: Vec<(usize, f32)>,
    pub train_spearman_mean: f64,
    pub distance_scale: f32,
}

/// A frozen GraphIRL encoder with its goal embedding and distance scale.
#[derive(Debug, Clone)]
pub struct GraphIrlReward {
    /// Fitted on robot-cleared frames: the robot's class and box are ordinary inputs.
    pub scene: SceneSpec,
    pub config: GraphIrlConfig,
    pub goal_embedding: Vec<f32>,
    pub distance_scale: f32,
    encoder: GraphIrlEncoder,
}

impl GraphIrlReward {
    /// Embeddings of a sequence of frames.
    pub fn embed_frames(&self, frames: &[&[ObjectBox]]) -> Vec<Vec<f32>> {
        embed(
            &self.encoder,
            &graphirl_batch(&self.scene, frames.iter().copied()),
        )
    }

    /// Dense reward `−s‖z − z_g‖` of every frame of an episode.
    pub fn dense(&self, ep: &Episode) -> Vec<f64> {
        let frames: Vec<&[ObjectBox]> = ep.frames.iter().map(|f| f.objects.as_slice()).collect();
        self.embed_frames(&frames)
            .iter()
            .map(|z| dense_reward(self.distance_scale, l2(z, &self.goal_embedding)) as f64)
            .collect()
    }
}

fn embed(encoder: &GraphIrlEncoder, batch: &GraphBatch) -> Vec<Vec<f32>> {
    if batch.len == 0 {
        return Vec::new();
    }
    let z = encoder.forward(GraphInput::from_batch(batch, &device::inference()));
    let d = z.dims()[1];
    z.into_data()
        .try_to_vec::<f32>()
        .expect("f32 embeddings")
        .chunks(d)
        .map(|c| c.to_vec())
        .collect()
}

/// Samples one TCC batch of `b` demos × `f` frames into `batch` (cleared first); returns
/// each frame's normalised time.
fn sample_frames(
    batch: &mut GraphBatch,
    graphs: &[GraphBatch],
    lens: &[usize],
    (b, f): (usize, usize),
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    batch.clear();
    let mut times = Vec::with_capacity(b * f);
    for (demo, idx) in sample_batch(rng, lens, b, f) {
        for &k in &idx {
            batch.extend_from(&graphs[demo], k);
            times.push(k as f32 / lens[demo] as f32);
        }
    }
    times
}

/// Trains the baseline on the successful demos of `dataset` that our trainer trains on.
pub fn train_graphirl(
    dataset: &Dataset,
    cfg: &TrainConfig,
    progress: bool,
) -> Result<(GraphIrlReward, GraphIrlReport), TrainError> {
    let started = Instant::now();
    let cleared = without_robot_flags(dataset);
    // Robot included and no goal classifier: the approach term has no place here (and no
    // robot node to find); the split is the same with or without it.
    let (split, mut rng) = split(&cleared, &cfg.without_approach())?;
    let spec = split.spec;
    let graphs: Vec<GraphBatch> = split
        .train
        .iter()
        .map(|e| graphirl_batch(&spec, e.frames.iter().map(|f| f.objects.as_slice())))
        .collect();
    let lens: Vec<usize> = split.train.iter().map(|e| e.len()).collect();
    let dev = device::training();
    dev.seed(rng.random());
    let model_cfg = GraphIrlConfig::new(spec.classes.len().max(1), spec.box_dim)
        .with_hidden(cfg.encoder.hidden)
        .with_embedding(cfg.encoder.embedding);
    let mut model = model_cfg.init(&dev);
    let mut optim = cfg.adam().init();
    let (b, f) = (cfg.batch_demos.min(graphs.len()), cfg.frames_per_demo);
    let bar = progress_bar("graphirl", cfg.steps, progress);
    let mut batch = GraphBatch::new(&spec);
    let (mut losses, mut acc, mut acc_n) = (Vec::new(), 0.0f32, 0usize);
    for step in 1..=cfg.steps {
        let times = sample_frames(&mut batch, &graphs, &lens, (b, f), &mut rng);
        let z = model
            .forward(GraphInput::from_batch(&batch, &dev))
            .reshape([b, f, cfg.encoder.embedding]);
        let t = Tensor::<2>::from_data(TensorData::new(times, [b, f]), &dev);
        let loss = tcc_loss(z, t, cfg.temperature, cfg.tcc);
        acc += loss.clone().into_scalar::<f32>();
        acc_n += 1;
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.learning_rate, model, grads);
        if step % cfg.log_every.max(1) == 0 || step == cfg.steps {
            let mean = acc / acc_n as f32;
            tracing::info!(stage = "graphirl", step, tcc = mean, "train");
            bar.set_message(format!("tcc {mean:.4}"));
            losses.push((step, mean));
            (acc, acc_n) = (0.0, 0);
        }
        bar.inc(1);
    }
    bar.finish();
    let encoder = reload_into(&model.valid(), model_cfg.init(&device::inference()));
    let train_z: Vec<Vec<Vec<f32>>> = graphs.iter().map(|g| embed(&encoder, g)).collect();
    let (goal, distance_scale) = goal_and_scale(&train_z);
    let train_sp: Vec<f64> = train_z
        .iter()
        .map(|z| spearman_with_time(&z.iter().map(|v| -l2(v, &goal) as f64).collect::<Vec<_>>()))
        .collect();
    let report = GraphIrlReport {
        train_demos: graphs.len(),
        steps: cfg.steps,
        losses,
        train_spearman_mean: train_sp.iter().sum::<f64>() / train_sp.len() as f64,
        distance_scale,
    };
    tracing::info!(
        stage = "graphirl",
        train_spearman = report.train_spearman_mean,
        seconds = started.elapsed().as_secs_f64(),
        "trained"
    );
    Ok((
        GraphIrlReward {
            scene: spec,
            config: model_cfg,
            goal_embedding: goal,
            distance_scale,
            encoder,
        },
        report,
    ))
}
