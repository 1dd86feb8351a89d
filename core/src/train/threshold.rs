//! The goal threshold `τ_c`: the smallest one (above a floor) with zero false positives on
//! held-out negatives (DESIGN 2.5).

use rand_chacha::ChaCha8Rng;

use super::classifier::{detection_noise, displaced_goals, Negative};
use super::{goal_frames, Segment, Stage};
use crate::augment::noisy_views;
use crate::dataset::{Episode, ObjectBox};
use crate::reward::{FrameScore, RewardModel};

/// The chosen `τ_c` and how it was chosen (stored in the bundle).
pub(super) struct Threshold {
    pub value: f32,
    pub rule: String,
}

/// The smallest float above `x` (at most 1; `0` for negative `x`).
fn next_up(x: f32) -> f32 {
    if x >= 1.0 {
        1.0
    } else {
        f32::from_bits(if x >= 0.0 { x.to_bits() + 1 } else { 0 })
    }
}

/// The largest goal probability in the final `q` of each `select` segment (positives) and
/// before `negative_fraction` of it (negatives).
fn segment_bounds(select: &[Vec<FrameScore>], q: f32, negative_fraction: f32) -> (f32, f32) {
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
    (neg_max, pos_max)
}

/// The largest goal probability on τ_c's negatives and on the held-out goal frames:
/// `select`'s segments (negatives before `negative_fraction` of each, positives in the final
/// `q`), every failure frame, displaced copies of the held-out segments' goal frames, and
/// with noise augmentation one noisy view of each failure and displaced copy.
pub(super) fn threshold_bounds(
    scorer: &RewardModel,
    select: &[Vec<FrameScore>],
    stage: &Stage,
    held_out: &[Segment],
    rng: &mut ChaCha8Rng,
) -> (f32, f32) {
    let cfg = stage.cfg;
    let q = cfg.classifier.goal_fraction;
    let (mut neg_max, pos_max) = segment_bounds(select, q, stage.negative_fraction);
    // Negative trajectories, and the first frame of each that counts.
    let mut negatives: Vec<Negative> = stage
        .failures
        .iter()
        .map(|e| (e.frames.iter().map(|f| f.objects.clone()).collect(), 0))
        .collect();
    negatives.extend(
        displaced_goals(held_out, cfg, rng)
            .into_iter()
            .map(|(_, n)| n),
    );
    let noisy: Vec<Negative> = if cfg.augment.classifier_copies == 0 {
        vec![]
    } else {
        negatives
            .iter()
            .map(|(frames, from)| {
                let noise = detection_noise(&cfg.augment, rng);
                let views = noisy_views(frames.iter().map(Vec::as_slice), &noise, "threshold");
                (views, *from)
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

/// Chooses `τ_c` from the held-out segments' scores `select` (validation segments, or the
/// training ones without validation demos: `rule_set` names which).
pub(super) fn select_threshold(
    scorer: &RewardModel,
    select: &[Vec<FrameScore>],
    rule_set: &str,
    stage: &Stage,
    held_out: &[Segment],
    rng: &mut ChaCha8Rng,
) -> Threshold {
    let (cfg, failures): (_, &[&Episode]) = (stage.cfg, stage.failures);
    let (neg_max, pos_max) = threshold_bounds(scorer, select, stage, held_out, rng);
    let floor = cfg.classifier.min_threshold;
    let value = if neg_max.is_finite() {
        next_up(neg_max).max(floor)
    } else {
        floor
    };
    let rule = format!(
        "smallest threshold >= {floor} with zero false positives on validation negatives: the first {:.0}% of {rule_set}, every frame of {} failure trajectories, {} displaced-goal copies of each held-out segment{}",
        stage.negative_fraction * 100.0,
        failures.len(),
        cfg.augment.displaced_copies,
        if cfg.augment.classifier_copies > 0 { ", and one detection-noise view of each failure and displaced copy" } else { "" }
    );
    if value > pos_max {
        tracing::warn!(stage = stage.label, goal_threshold = value, pos_max, "no validation goal frame reaches the zero-false-positive threshold: the goal bonus will rarely fire");
    }
    Threshold { value, rule }
}
