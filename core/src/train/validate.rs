//! What training measured: the stage's validation metrics with its final threshold, and the
//! report stored in the manifest.

use std::time::Instant;

use serde::Serialize;

use super::encoder::TrainedEncoder;
use super::{goal_frames, slice, Segment, Stage};
use crate::metrics::{discrimination, precision_recall, spearman_with_time, PrecisionRecall};
use crate::reward::l2;
use crate::reward::{FrameScore, RewardModel};

pub use super::encoder::LossLog;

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

/// Scores of each segment's frames (activity over its whole episode).
pub(super) fn segment_scores(m: &RewardModel, segs: &[Segment]) -> Vec<Vec<FrameScore>> {
    segs.iter()
        .map(|s| slice(m.score_episode(s.episode), s))
        .collect()
}

/// The dense reward `−s·d` (plus the approach term) of each frame of each trajectory.
fn dense(scores: &[Vec<FrameScore>], distance_scale: f32) -> Vec<Vec<f64>> {
    scores
        .iter()
        .map(|s| s.iter().map(|x| x.dense(distance_scale) as f64).collect())
        .collect()
}

/// Goal flags on validation: positives are each segment's final `q`, negatives every
/// other validation frame and every failure frame.
fn goal_validation(val: &[Vec<FrameScore>], fails: &[Vec<FrameScore>], q: f32) -> PrecisionRecall {
    let (mut pred, mut actual) = (vec![], vec![]);
    for sc in val {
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
}

/// What went into a stage's report besides the scorer: the encoder's training, the
/// training segments' embeddings and the goal embedding.
pub(super) struct Measured<'m> {
    pub encoder: &'m TrainedEncoder,
    pub train_z: &'m [Vec<Vec<f32>>],
    pub goal: &'m [f32],
    /// When the stage started.
    pub started: Instant,
}

/// The stage's report with the final `scorer`: ρ and Spearman on validation segments vs
/// failures, Spearman on the training segments and the goal flag's precision / recall.
pub(super) fn stage_report(stage: &Stage, scorer: &RewardModel, m: Measured) -> TrainReport {
    let (val, failures) = (stage.val, stage.failures);
    let params = &scorer.params;
    let distance_scale = params.distance_scale;
    let val_scores = segment_scores(scorer, val);
    let fails: Vec<Vec<FrameScore>> = failures.iter().map(|e| scorer.score_episode(e)).collect();
    let rho = discrimination(
        &dense(&val_scores, distance_scale),
        &dense(&fails, distance_scale),
    );
    let val_sp: Vec<f64> = dense(&val_scores, distance_scale)
        .iter()
        .map(|r| spearman_with_time(r))
        .collect();
    let train_sp: Vec<f64> = m
        .train_z
        .iter()
        .map(|z| spearman_with_time(&z.iter().map(|v| -l2(v, m.goal) as f64).collect::<Vec<_>>()))
        .collect();
    let goal_validation = (!val.is_empty())
        .then(|| goal_validation(&val_scores, &fails, stage.cfg.classifier.goal_fraction));
    let encoder_seconds = m.encoder.seconds;
    TrainReport {
        train_demos: stage.train.len(),
        validation_demos: val.len(),
        failures: failures.len(),
        steps: stage.steps,
        encoder_seconds,
        seconds_per_step: encoder_seconds / stage.steps as f64,
        total_seconds: m.started.elapsed().as_secs_f64(),
        losses: m.encoder.losses.clone(),
        rho,
        validation_spearman_mean: (!val_sp.is_empty())
            .then(|| val_sp.iter().sum::<f64>() / val_sp.len() as f64),
        validation_spearman_min: val_sp.iter().cloned().reduce(f64::min),
        train_spearman_mean: train_sp.iter().sum::<f64>() / train_sp.len() as f64,
        goal_validation,
        goal_threshold: params.goal_threshold,
        threshold_rule: params.threshold_rule.clone(),
        distance_scale,
    }
}
