//! The goal threshold `τ_c`: the smallest one (above a floor) that fires on at most a set
//! fraction (by default none) of the held-out negative trajectories (DESIGN 2.5).

use rand_chacha::ChaCha8Rng;

use super::classifier::{detection_noise, displaced_goals, Negative};
use super::{goal_frames, Segment, Stage};
use crate::augment::noisy_views;
use crate::config::TrainConfig;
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

/// The largest goal probability of `scores` (`-∞` when empty), a frame the placement gate
/// stops counting as 0: no threshold fires on it, and its trajectory still counts as a
/// negative.
fn peak<'a>(scores: impl IntoIterator<Item = &'a FrameScore>) -> f32 {
    scores.into_iter().fold(f32::NEG_INFINITY, |m, x| {
        m.max(if x.placed { x.goal_prob } else { 0.0 })
    })
}

/// Per `select` segment, the largest goal probability before `negative_fraction` of it
/// (a negative trajectory; segments with no such frame are left out); and the largest in
/// the final `q` of any of them (the positives).
fn segment_bounds(select: &[Vec<FrameScore>], q: f32, negative_fraction: f32) -> (Vec<f32>, f32) {
    let (mut negatives, mut pos_max) = (vec![], f32::NEG_INFINITY);
    for sc in select {
        let len = sc.len();
        let pos_from = len - goal_frames(len, q);
        let neg_until = ((negative_fraction * len as f32).floor() as usize).min(pos_from);
        if neg_until > 0 {
            negatives.push(peak(&sc[..neg_until]));
        }
        pos_max = pos_max.max(peak(&sc[pos_from..]));
    }
    (negatives, pos_max)
}

/// Where a negative trajectory of τ_c's comes from (logged with its peaks).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Source {
    SegmentStart,
    Failure,
    DisplacedGoal,
    NoisyFailure,
    NoisyDisplacedGoal,
}

impl Source {
    const ALL: [Source; 5] = [
        Source::SegmentStart,
        Source::Failure,
        Source::DisplacedGoal,
        Source::NoisyFailure,
        Source::NoisyDisplacedGoal,
    ];

    fn label(self) -> &'static str {
        match self {
            Source::SegmentStart => "held-out segment start",
            Source::Failure => "failure",
            Source::DisplacedGoal => "displaced goal",
            Source::NoisyFailure => "noisy failure",
            Source::NoisyDisplacedGoal => "noisy displaced goal",
        }
    }

    /// The source of a detection-noise view of a trajectory from `self`.
    fn noisy(self) -> Source {
        match self {
            Source::Failure => Source::NoisyFailure,
            Source::DisplacedGoal => Source::NoisyDisplacedGoal,
            other => other,
        }
    }
}

/// The largest goal probability of each of τ_c's negative trajectories (with its source),
/// and of the held-out goal frames: `select`'s segments (negatives before
/// `negative_fraction` of each, positives in the final `q`), the failures, displaced copies
/// of the held-out segments' goal frames, and with noise augmentation one noisy view of
/// each failure and displaced copy.
fn threshold_bounds(
    scorer: &RewardModel,
    select: &[Vec<FrameScore>],
    stage: &Stage,
    held_out: &[Segment],
    rng: &mut ChaCha8Rng,
) -> (Vec<(Source, f32)>, f32) {
    let cfg = stage.cfg;
    let q = cfg.classifier.goal_fraction;
    let (starts, pos_max) = segment_bounds(select, q, stage.negative_fraction);
    let mut peaks: Vec<(Source, f32)> = starts
        .into_iter()
        .map(|p| (Source::SegmentStart, p))
        .collect();
    // Negative trajectories, the first frame of each that counts, and their source.
    let mut negatives: Vec<(Negative, Source)> = stage
        .failures
        .iter()
        .map(|e| {
            let frames = e.frames.iter().map(|f| f.objects.clone()).collect();
            ((frames, 0), Source::Failure)
        })
        .collect();
    if cfg.classifier.threshold_displaced {
        negatives.extend(
            displaced_goals(held_out, cfg, rng)
                .into_iter()
                .map(|(_, n)| (n, Source::DisplacedGoal)),
        );
    }
    let noisy: Vec<(Negative, Source)> = if cfg.augment.classifier_copies == 0 {
        vec![]
    } else {
        negatives
            .iter()
            .map(|((frames, from), source)| {
                let noise = detection_noise(&cfg.augment, rng);
                let views = noisy_views(frames.iter().map(Vec::as_slice), &noise, "threshold");
                ((views, *from), source.noisy())
            })
            .collect()
    };
    for ((frames, from), source) in negatives.iter().chain(&noisy) {
        let views: Vec<&[ObjectBox]> = frames.iter().map(Vec::as_slice).collect();
        peaks.push((*source, peak(&scorer.score_trajectory(&views)[*from..])));
    }
    (peaks, pos_max)
}

/// Per source: trajectories, how many peak at or above the best held-out goal frame, and
/// the highest peak (why τ_c is where it is).
fn log_sources(stage: &str, peaks: &[(Source, f32)], pos_max: f32) {
    for source in Source::ALL {
        let mine: Vec<f32> = peaks
            .iter()
            .filter(|(s, _)| *s == source)
            .map(|(_, p)| *p)
            .collect();
        if !mine.is_empty() {
            tracing::info!(
                stage,
                source = source.label(),
                trajectories = mine.len(),
                above_best_goal = mine.iter().filter(|p| **p >= pos_max).count(),
                peak = mine.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                "goal-threshold negatives"
            );
        }
    }
}

/// The smallest threshold ≥ `floor` above all but `⌊rate·n⌋` of the `n` negative
/// trajectories' `peaks` (`rate = 0`: above every one; trajectories with no scored frame,
/// peak `-∞`, do not count).
fn tolerant_threshold(mut peaks: Vec<f32>, rate: f32, floor: f32) -> f32 {
    peaks.retain(|p| p.is_finite());
    peaks.sort_by(|a, b| b.total_cmp(a));
    let allowed = (rate * peaks.len() as f32).floor() as usize;
    peaks.get(allowed).map_or(floor, |&p| next_up(p).max(floor))
}

/// What τ_c's negatives were, in words (the bundle's `threshold_rule`).
fn negatives_text(
    cfg: &TrainConfig,
    negative_fraction: f32,
    rule_set: &str,
    failures: usize,
) -> String {
    let mut parts = vec![
        format!("the first {:.0}% of {rule_set}", negative_fraction * 100.0),
        format!("every frame of {failures} failure trajectories"),
    ];
    let displaced = cfg.classifier.threshold_displaced && cfg.augment.displaced_copies > 0;
    if displaced {
        parts.push(format!(
            "{} displaced-goal copies of each held-out segment",
            cfg.augment.displaced_copies
        ));
    }
    if cfg.augment.classifier_copies > 0 {
        parts.push(
            if displaced {
                "one detection-noise view of each failure and displaced copy"
            } else {
                "one detection-noise view of each failure"
            }
            .into(),
        );
    }
    let last = parts.pop().expect("two parts at least");
    format!("{}, and {last}", parts.join(", "))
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
    let (peaks, pos_max) = threshold_bounds(scorer, select, stage, held_out, rng);
    log_sources(stage.label, &peaks, pos_max);
    let peaks: Vec<f32> = peaks.into_iter().map(|(_, p)| p).collect();
    let trajectories = peaks.iter().filter(|p| p.is_finite()).count();
    let (floor, rate) = (
        cfg.classifier.min_threshold,
        cfg.classifier.false_positive_rate,
    );
    let value = tolerant_threshold(peaks, rate, floor);
    let tolerance = if rate > 0.0 {
        format!(
            "firing on at most {:.1}% ({} of {trajectories})",
            rate * 100.0,
            (rate * trajectories as f32).floor()
        )
    } else {
        "with zero false positives".into()
    };
    let rule = format!(
        "smallest threshold >= {floor} {tolerance} on validation negatives: {}",
        negatives_text(cfg, stage.negative_fraction, rule_set, failures.len())
    );
    if value > pos_max {
        tracing::warn!(
            stage = stage.label,
            goal_threshold = value,
            pos_max,
            "no validation goal frame reaches the threshold: the goal bonus will rarely fire"
        );
    }
    Threshold { value, rule }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_rate_is_above_every_negative() {
        let t = tolerant_threshold(vec![0.7, 0.95, f32::NEG_INFINITY, 0.6], 0.0, 0.5);
        assert_eq!(t, next_up(0.95));
    }

    #[test]
    fn a_rate_leaves_the_highest_outliers_above() {
        // 20 trajectories, 5 %: the single highest may fire, the second may not.
        let mut peaks: Vec<f32> = (0..18).map(|i| 0.5 + i as f32 * 0.01).collect();
        peaks.extend([0.99, 0.8]);
        assert_eq!(tolerant_threshold(peaks.clone(), 0.05, 0.5), next_up(0.8));
        // 4.9 % of 20 rounds down to none.
        assert_eq!(tolerant_threshold(peaks, 0.049, 0.5), next_up(0.99));
    }

    #[test]
    fn the_floor_holds_and_no_negatives_give_the_floor() {
        assert_eq!(tolerant_threshold(vec![0.1, 0.2], 0.0, 0.5), 0.5);
        assert_eq!(tolerant_threshold(vec![f32::NEG_INFINITY], 0.0, 0.5), 0.5);
        assert_eq!(tolerant_threshold(vec![0.9, 0.6], 0.5, 0.5), next_up(0.6));
    }

    #[test]
    fn the_rule_names_only_the_negatives_that_set_it() {
        let mut cfg = TrainConfig::default();
        cfg.augment.displaced_copies = 3;
        cfg.augment.classifier_copies = 1;
        let with = negatives_text(&cfg, 0.5, "validation segments", 10);
        assert_eq!(
            with,
            "the first 50% of validation segments, every frame of 10 failure trajectories, \
             3 displaced-goal copies of each held-out segment, and one detection-noise view \
             of each failure and displaced copy"
        );
        cfg.classifier.threshold_displaced = false;
        let without = negatives_text(&cfg, 0.5, "validation segments", 10);
        assert!(!without.contains("displaced"), "{without}");
        assert!(without.ends_with("and one detection-noise view of each failure"));
        cfg.augment.classifier_copies = 0;
        let bare = negatives_text(&cfg, 0.5, "validation segments", 10);
        assert_eq!(
            bare,
            "the first 50% of validation segments, and every frame of 10 failure trajectories"
        );
    }
}
