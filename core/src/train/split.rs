//! The trainer's view of a dataset: which demos train, which validate, which are failures.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::TrainError;
use crate::config::TrainConfig;
use crate::dataset::{Dataset, Episode};
use crate::scene::SceneSpec;

/// The trainer's view of a dataset: the seeded shuffle of successful demos split into
/// training and held-out validation demos, the failures (those the goal classifier trains
/// on, and the others), and the scene spec fitted on every frame (each frame checked
/// against it).
pub(crate) struct Split<'a> {
    pub train: Vec<&'a Episode>,
    pub val: Vec<&'a Episode>,
    /// `τ_c`'s and ρ's negatives.
    pub failures: Vec<&'a Episode>,
    /// The goal classifier's negatives (`classifier.failure_fraction` of them).
    pub classifier_failures: Vec<&'a Episode>,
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
    let (classifier_failures, failures) = partition_failures(
        dataset.failures().filter(|e| !e.is_empty()).collect(),
        cfg.classifier.failure_fraction,
    );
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
    let mut spec = SceneSpec::fit(
        dataset.box_dim,
        dataset
            .episodes
            .iter()
            .flat_map(|e| e.frames.iter().map(|f| f.objects.as_slice())),
    )
    .with_graph(cfg.graph);
    // The placement gate and the approach sequence's gates read slot centres.
    spec.slot_centres = cfg.placement.enabled || cfg.approach.sequence;
    if cfg.approach.enabled() {
        let none = || {
            TrainError::Data(
                "approach.weight > 0, but no training demo has a robot node (two with \
                 approach.grip) and an object that moves approach.onset from its start"
                    .into(),
            )
        };
        if cfg.approach.grip {
            spec.grip =
                Some(super::approach::fit_grip(&train, cfg.approach.onset).ok_or_else(none)?);
        } else {
            spec.effector =
                Some(super::approach::fit_effector(&train, cfg.approach.onset).ok_or_else(none)?);
        }
        if cfg.approach.clearance.is_some() {
            spec.hand = Some(
                super::approach::fit_hand(&train, cfg.approach.onset).ok_or_else(|| {
                    TrainError::Data(
                        "approach.clearance is set, but no robot node is above the object \
                         the training demos move first at their last frames"
                            .into(),
                    )
                })?,
            );
        }
    }
    tracing::info!(
        train = train.len(),
        validation = val.len(),
        failures = failures.len(),
        classifier_failures = classifier_failures.len(),
        classes = spec.classes.len(),
        slots = spec.slots.len(),
        nodes = spec.max_objects,
        effector = ?spec.effector,
        grip = ?spec.grip,
        hand = ?spec.hand,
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
            classifier_failures,
            spec,
        },
        rng,
    ))
}

/// `fraction` of `failures`, spread evenly over their order (failure `i` is taken when
/// `⌊(i+1)·fraction⌋` steps up), and the rest. No RNG, so the seeded stream and every
/// model trained with `fraction` 0 stay as they were.
fn partition_failures<T>(failures: Vec<T>, fraction: f32) -> (Vec<T>, Vec<T>) {
    let taken = |i: usize| ((i + 1) as f32 * fraction).floor() > (i as f32 * fraction).floor();
    let (mut picked, mut rest) = (vec![], vec![]);
    for (i, e) in failures.into_iter().enumerate() {
        if taken(i) {
            picked.push(e);
        } else {
            rest.push(e);
        }
    }
    (picked, rest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Episode;

    fn episodes(n: usize) -> Vec<Episode> {
        (0..n)
            .map(|i| Episode {
                id: format!("fail-{i}"),
                source: "failures.jsonl".into(),
                success: false,
                frames: vec![],
            })
            .collect()
    }

    fn ids(eps: &[&Episode]) -> Vec<String> {
        eps.iter().map(|e| e.id.clone()).collect()
    }

    #[test]
    fn failures_are_partitioned_evenly_and_completely() {
        let eps = episodes(7);
        let all: Vec<&Episode> = eps.iter().collect();
        let (none, every) = partition_failures(all.clone(), 0.0);
        assert!(none.is_empty());
        assert_eq!(every.len(), 7);
        let (half, other) = partition_failures(all.clone(), 0.5);
        assert_eq!(ids(&half), ["fail-1", "fail-3", "fail-5"]);
        assert_eq!(ids(&other), ["fail-0", "fail-2", "fail-4", "fail-6"]);
        let (whole, left) = partition_failures(all, 1.0);
        assert_eq!(whole.len(), 7);
        assert!(left.is_empty());
    }
}
