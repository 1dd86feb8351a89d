//! The goal classifier on frozen embeddings (DESIGN 2.5): its examples (training segments,
//! their noisy copies, displaced- and raised-goal negatives) and class-balanced BCE training.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::activation::log_sigmoid;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{goal_frames, slice, Segment, Stage};
use crate::augment::{displaced, manipulated, noisy_frames, raised, Displacement};
use crate::bundle::reload_into;
use crate::config::{AugmentSettings, TrainConfig};
use crate::dataset::ObjectBox;
use crate::device;
use crate::model::{GoalClassifier, GoalClassifierConfig};
use crate::noise::DetectionNoise;
use crate::reward::RewardModel;

/// Embedded frames and their goal labels.
pub(super) type Labelled = (Vec<Vec<f32>>, Vec<bool>);

/// A trajectory of frames and the first frame of it that counts as a negative.
pub(super) type Negative = (Vec<Vec<ObjectBox>>, usize);

/// The augmentation's detection noise with a seed drawn from `rng`.
pub(super) fn detection_noise(a: &AugmentSettings, rng: &mut ChaCha8Rng) -> DetectionNoise {
    DetectionNoise {
        center_sigma: a.center_sigma,
        scale_sigma: a.extent_sigma,
        seed: rng.random(),
        robots: true,
    }
}

/// The goal classifier's training set: each training segment (its final `q` positive),
/// its noisy copies, its goal frames with a manipulated object displaced (negatives), and
/// the stage's classifier failures with their noisy copies (negatives).
pub(super) fn classifier_examples(
    probe: &RewardModel,
    stage: &Stage,
    train_z: &[Vec<Vec<f32>>],
    rng: &mut ChaCha8Rng,
) -> Vec<Labelled> {
    let (train, cfg) = (stage.train, stage.cfg);
    let q = cfg.classifier.goal_fraction;
    let labels =
        |len: usize| -> Vec<bool> { (0..len).map(|i| i >= len - goal_frames(len, q)).collect() };
    let mut out: Vec<Labelled> = train_z
        .iter()
        .map(|z| (z.clone(), labels(z.len())))
        .collect();
    let embed = |frames: &[Vec<ObjectBox>]| {
        probe.embed_frames(&frames.iter().map(Vec::as_slice).collect::<Vec<_>>())
    };
    for _ in 0..cfg.augment.classifier_copies {
        for seg in train {
            let noise = detection_noise(&cfg.augment, rng);
            let z = slice(embed(&noisy_frames(seg.episode, &noise)), seg);
            out.push((z.clone(), labels(z.len())));
        }
    }
    let negative = |z: Vec<Vec<f32>>| -> Labelled {
        let n = z.len();
        (z, vec![false; n])
    };
    for (_, (frames, from)) in displaced_goals(train, cfg, rng) {
        out.push(negative(embed(&frames)[from..].to_vec()));
    }
    for (_, (frames, from)) in raised_goals(train, cfg, rng) {
        out.push(negative(embed(&frames)[from..].to_vec()));
    }
    for failure in stage.classifier_failures {
        out.push(negative(probe.embed_trajectory(failure)));
        for _ in 0..cfg.augment.classifier_copies {
            let noise = detection_noise(&cfg.augment, rng);
            out.push(negative(embed(&noisy_frames(failure, &noise))));
        }
    }
    out
}

/// `augment.displaced_copies` displaced-goal trajectories per segment (the segment's index,
/// its frames up to the segment's end, and the first displaced frame): its goal frames
/// with one manipulated object moved elsewhere.
pub(super) fn displaced_goals(
    segs: &[Segment],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<(usize, Negative)> {
    let a = &cfg.augment;
    let how = Displacement {
        min: a.displace_min,
        max: a.displace_max,
        lift: a.displace_lift,
        away: a.displace_away,
    };
    goal_edits(segs, cfg, a.displaced_copies, rng, |seg, id, from, rng| {
        Some(displaced(seg.episode, seg.end, from, id, how, rng))
    })
}

/// `augment.raised_copies` raised-goal trajectories per segment (the segment's index, its
/// frames up to the segment's end, and the first raised frame): its goal frames with one
/// manipulated object held `raise_min..raise_max` above where it rests. No RNG draw when
/// off.
pub(super) fn raised_goals(
    segs: &[Segment],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<(usize, Negative)> {
    let a = &cfg.augment;
    goal_edits(segs, cfg, a.raised_copies, rng, |seg, id, from, rng| {
        let by = a.raise_min + (a.raise_max - a.raise_min) * rng.random::<f32>();
        raised(seg.episode, seg.end, from, id, by)
    })
}

/// `copies` edited goal trajectories per segment that moved an object (the segment's
/// index, the frames, the first edited frame): `edit` gets the segment, one of its
/// manipulated objects drawn at random and the first goal frame; `None` makes no copy.
fn goal_edits(
    segs: &[Segment],
    cfg: &TrainConfig,
    copies: usize,
    rng: &mut ChaCha8Rng,
    mut edit: impl FnMut(&Segment, &str, usize, &mut ChaCha8Rng) -> Option<Vec<Vec<ObjectBox>>>,
) -> Vec<(usize, Negative)> {
    let a = &cfg.augment;
    let mut out = Vec::new();
    for _ in 0..copies {
        for (k, seg) in segs.iter().enumerate() {
            let moved = manipulated(seg.episode, seg.start, seg.end, a.manipulated_move);
            if moved.is_empty() {
                continue;
            }
            let id = &moved[rng.random_range(0..moved.len())];
            let from = seg.end + 1 - goal_frames(seg.len(), cfg.classifier.goal_fraction);
            out.extend(edit(seg, id, from, rng).map(|f| (k, (f, from))));
        }
    }
    out
}

/// Embeddings `[n, d]`, labels and class-balancing weights of the examples, flattened.
fn balanced_set(examples: &[Labelled]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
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
    (xs, ys, weights)
}

/// Class-balanced BCE on frozen embeddings.
pub(super) fn train_classifier(
    examples: &[Labelled],
    cfg: &TrainConfig,
    cls_cfg: &GoalClassifierConfig,
    rng: &mut ChaCha8Rng,
) -> GoalClassifier {
    let dev = device::training();
    dev.seed(rng.random());
    let (mut xs, ys, weights) = balanced_set(examples);
    let (n, d) = (ys.len(), cls_cfg.embedding);
    let standardisation = cfg.classifier.standardize.then(|| standardise(&mut xs, d));
    let x = Tensor::<2>::from_data(TensorData::new(xs, [n, d]), &dev);
    let y = Tensor::<1>::from_data(TensorData::new(ys, [n]), &dev);
    let w = Tensor::<1>::from_data(TensorData::new(weights, [n]), &dev);
    let mut model = cls_cfg.init(&dev);
    let mut optim = cfg.adam().init();
    for _ in 0..cfg.classifier.steps {
        let logits = model.forward(x.clone());
        let ll = y.clone() * log_sigmoid(logits.clone())
            + y.clone().neg().add_scalar(1.0) * log_sigmoid(logits.neg());
        let loss = (ll * w.clone()).mean().neg();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.classifier.learning_rate, model, grads);
    }
    let trained = reload_into(&model.valid(), cls_cfg.init(&device::inference()));
    match standardisation {
        Some((mean, std)) => trained.fold_standardisation(&mean, &std),
        None => trained,
    }
}

/// Standardises the rows of `xs` (`[n, d]`) per column in place; the means and stds used.
/// The embedding's spread near the goal is a few hundredths: unscaled, a small MLP barely
/// moves off a constant in `classifier.steps` steps. A column's std is floored at 10⁻³ of
/// the mean std, so a column that never varies stays harmless.
fn standardise(xs: &mut [f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (xs.len() / d).max(1) as f64;
    let mut mean = vec![0f64; d];
    for row in xs.chunks(d) {
        row.iter()
            .zip(&mut mean)
            .for_each(|(x, m)| *m += *x as f64 / n);
    }
    let mut var = vec![0f64; d];
    for row in xs.chunks(d) {
        for ((x, m), v) in row.iter().zip(&mean).zip(&mut var) {
            *v += (*x as f64 - m).powi(2) / n;
        }
    }
    let floor = 1e-3 * var.iter().map(|v| v.sqrt()).sum::<f64>() / d as f64;
    let std: Vec<f32> = var
        .iter()
        .map(|v| v.sqrt().max(floor).max(1e-12) as f32)
        .collect();
    let mean: Vec<f32> = mean.into_iter().map(|m| m as f32).collect();
    for row in xs.chunks_mut(d) {
        for ((x, m), s) in row.iter_mut().zip(&mean).zip(&std) {
            *x = (*x - m) / s;
        }
    }
    (mean, std)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::dataset::{DatasetFrame, Episode};

    /// `n` frames: cube `a` slides from x = 0 to 1 (the manipulated object), `b` stays.
    fn episode(n: usize) -> Episode {
        let boxed = |id: &str, x: f32| ObjectBox {
            id: id.into(),
            class: id.into(),
            robot: false,
            center: vec![x, 0.0, 0.02],
            half_extents: vec![0.02; 3],
            orientation: vec![],
        };
        let frames = (0..n)
            .map(|t| DatasetFrame {
                episode: "e".into(),
                step: t as u64,
                objects: vec![boxed("a", t as f32 / (n - 1) as f32), boxed("b", 2.0)],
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
    fn displaced_and_raised_goals_start_at_the_goal_frames() {
        let ep = episode(20);
        let segs = [Segment::whole(&ep)];
        let mut cfg = TrainConfig::default();
        cfg.classifier.goal_fraction = 0.1; // 2 goal frames
        cfg.augment.displaced_copies = 1;
        let from = |cfg: &TrainConfig| {
            let out = displaced_goals(&segs, cfg, &mut ChaCha8Rng::seed_from_u64(0));
            assert_eq!(out.len(), 1);
            out[0].1 .1
        };
        assert_eq!(from(&cfg), 18);

        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(raised_goals(&segs, &cfg, &mut rng).is_empty(), "off");
        cfg.augment.raised_copies = 2;
        let raised = raised_goals(&segs, &cfg, &mut rng);
        assert_eq!(raised.len(), 2);
        for (k, (frames, from)) in raised {
            assert_eq!((k, from), (0, 18));
            let lift = frames[19][0].center[2] - ep.frames[19].objects[0].center[2];
            let (lo, hi) = (cfg.augment.raise_min, cfg.augment.raise_max);
            assert!((lo - 1e-6..=hi + 1e-6).contains(&lift), "{lift}");
            assert_eq!(
                frames[17][0], ep.frames[17].objects[0],
                "before the goal frames"
            );
            assert_eq!(frames[19][1], ep.frames[19].objects[1], "b stays");
        }
    }
}
