//! Training configuration (`gordon train --config FILE`, JSON). Every field has the
//! DESIGN default; a file overrides any subset.

use burn::optim::decay::WeightDecayConfig;
use burn::optim::AdamConfig;
use serde::{Deserialize, Serialize};

use crate::activity::ActivityConfig;
use crate::approach::ApproachSettings;
use crate::discovery::DiscoveryConfig;
use crate::loss::{ReconWeights, TccVariant};
use crate::placement::PlacementSettings;
use crate::rest::RestSettings;
use crate::scene::GraphFeatures;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderSettings {
    pub layers: usize,
    pub hidden: usize,
    pub heads: usize,
    pub class_embedding: usize,
    pub embedding: usize,
}

impl Default for EncoderSettings {
    fn default() -> Self {
        Self {
            layers: 3,
            hidden: 128,
            heads: 4,
            class_embedding: 32,
            embedding: 32,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassifierSettings {
    pub hidden: usize,
    pub steps: usize,
    pub learning_rate: f64,
    /// Final fraction `q` of each (time-normalised) demo labelled as goal.
    pub goal_fraction: f32,
    /// Validation-demo frames before this fraction of their demo are negatives when
    /// choosing `τ_c` (with every failure frame); later frames approach the goal and their
    /// label is ambiguous, so they are left out.
    pub negative_fraction: f32,
    /// `τ_c` never goes below this (the classifier is class-balanced, so 0.5 is its
    /// natural decision boundary).
    pub min_threshold: f32,
    /// Fraction of `τ_c`'s negative trajectories (each failure, displaced copy, noisy view
    /// and held-out segment start) on which the bonus may still fire (0: none, the
    /// paper's rule). One outlier frame among a few hundred synthetic negatives otherwise
    /// sets `τ_c` above every real success.
    pub false_positive_rate: f32,
    /// Whether displaced-goal copies (`augment.displaced_copies`) of the held-out segments
    /// count among `τ_c`'s negatives (they always train the classifier). They are the
    /// hardest negatives there are, the goal scene with one object moved; where the
    /// classifier cannot tell a third of them from the goal (PegInsertionSide: the peg
    /// backed out of the hole), they lift `τ_c` above every real success.
    pub threshold_displaced: bool,
    /// Fraction of the failures whose every frame (clean and through
    /// `augment.classifier_copies` noisy views) trains the classifier as a negative; the
    /// others stay `τ_c`'s and ρ's negatives. 0 (DESIGN: the classifier sees demos only)
    /// leaves near-goal failures (StackPyramid's top cube pushed beside the pair, or
    /// bridged over a pair that is not touching) to score like the goal.
    pub failure_fraction: f32,
    /// Whether the classifier trains on standardised embeddings (per dimension, over its
    /// training frames; folded into its first layer afterwards, so serving is unchanged).
    /// Off (the paper's plain MLP) leaves it near a constant where the embedding's spread
    /// is small: StackPyramid's goal and near-goal frames all scored 0.8–0.86.
    pub standardize: bool,
}

/// Training-time augmentation (off by default: DESIGN trains on the demos as recorded).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentSettings {
    /// Probability that a demo sampled into an encoder batch is seen through detection
    /// noise (fresh noise each time; activity recomputed on the noisy trajectory). The
    /// reconstruction targets stay the clean boxes, so the encoder learns to see through
    /// the noise.
    pub noise_probability: f32,
    /// Centre noise σ per axis (dataset units) and half-extent scale noise σ.
    pub center_sigma: f32,
    pub extent_sigma: f32,
    /// Noisy copies of every training demo the goal classifier trains on besides the
    /// clean one.
    pub classifier_copies: usize,
    /// Per training demo, copies of its goal frames with one manipulated object (one that
    /// moved more than `manipulated_move` during the demo) displaced, as goal-classifier
    /// negatives: the goal is where objects are relative to each other, so the same
    /// scene with the object elsewhere is not the goal.
    pub displaced_copies: usize,
    /// Horizontal displacement range and largest lift (dataset units, metres on ManiSkill).
    pub displace_min: f32,
    pub displace_max: f32,
    pub displace_lift: f32,
    pub manipulated_move: f32,
    /// Measure the displacement from the nearest other object (boxes more than 10× wider
    /// than the object, the table, left out): the displaced object ends `displace_min..max`
    /// further from it than the demo left it (`augment::ring_offset`). Off: from where the
    /// object ended, in a uniform direction; on region targets (PushCube's disc) that step
    /// may land inside the region, a success labelled as a negative.
    pub displace_away: bool,
    /// Displaced goal frames per encoder step whose embeddings are pushed away from their
    /// own goal frame's (0: off, the paper's objective). TCC alone learns what changes
    /// over a demo; where the object only moves in a few frames (PushCube's push) the
    /// embedding then encodes *that* it moved, not where it is relative to the target.
    pub encoder_displaced: usize,
    /// The displaced frame must be at least `encoder_margin` × the segment's start-to-goal
    /// embedding distance from its goal frame (hinge; the start distance is not trained).
    pub encoder_margin: f32,
    /// Weight of that term in the encoder loss.
    pub encoder_weight: f32,
    /// Frame pairs per encoder step ordered by progress (0: off): the frame in which the
    /// manipulated objects are nearer their final place embeds nearer the goal frame, by
    /// `progress_margin` × (start-to-goal distance) × (difference in progress)
    /// (`train::progress`). Keeps the reward's rise where the displaced-goal hinge alone
    /// flattens it.
    pub encoder_progress: usize,
    pub progress_margin: f32,
    pub progress_weight: f32,
    /// Per segment, displaced goal copies (`augment::displaced`) placed in that ordering
    /// as far along as a demo frame with the object as far from its final place: a goal
    /// with the object off target ranks *between* demo frames instead of being pushed away
    /// from every frame (0: none).
    pub progress_displaced: usize,
    /// Per training demo, copies of its goal frames with one manipulated object raised in
    /// place by `raise_min..raise_max` (dataset units), as goal-classifier negatives (0:
    /// none). Where success rests the object on its place (PushCube's disc, a stack), the
    /// same place held in the air is not the goal; the displaced copies never show it, as
    /// they always move the object 5 cm or more sideways, and SAC found that hole.
    pub raised_copies: usize,
    pub raise_min: f32,
    pub raise_max: f32,
    /// Raised goal frames per encoder step pushed from their own goal frame's embedding by
    /// the displaced-goal hinge's `encoder_margin` and `encoder_weight` (0: off; needs
    /// `raised_copies`). Why: the classifier reads the frozen embedding, and what no demo
    /// varies (PushCube's cube never leaves the table) TCC and reconstruction need not
    /// encode: with raised copies for the classifier alone its false positives on a held
    /// cube rose (0.75 → 1.00 of `hover` episodes).
    pub encoder_raised: usize,
}

impl Default for AugmentSettings {
    fn default() -> Self {
        Self {
            noise_probability: 0.0,
            center_sigma: 0.01,
            extent_sigma: 0.05,
            classifier_copies: 0,
            displaced_copies: 0,
            displace_min: 0.05,
            displace_max: 0.15,
            displace_lift: 0.1,
            manipulated_move: 0.02,
            displace_away: false,
            encoder_displaced: 0,
            encoder_margin: 0.5,
            encoder_weight: 1.0,
            encoder_progress: 0,
            progress_margin: 1.0,
            progress_weight: 1.0,
            progress_displaced: 0,
            raised_copies: 0,
            raise_min: 0.008,
            raise_max: 0.03,
            encoder_raised: 0,
        }
    }
}

impl Default for ClassifierSettings {
    fn default() -> Self {
        Self {
            hidden: 64,
            steps: 1000,
            learning_rate: 1e-3,
            goal_fraction: 0.03,
            negative_fraction: 0.5,
            min_threshold: 0.5,
            false_positive_rate: 0.0,
            threshold_displaced: true,
            failure_fraction: 0.0,
            standardize: false,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    pub steps: usize,
    pub learning_rate: f64,
    /// Adam's L2 weight decay (the encoder's and the goal classifier's).
    pub weight_decay: f32,
    /// Adam's other settings (β₁, β₂, ε, AMSGrad, gradient clipping), burn's
    /// [`AdamConfig`]; its weight decay is [`Self::weight_decay`] (left unset here). Configs
    /// written before this field existed load with burn's defaults, which training used.
    /// Given, it is a whole `AdamConfig` (burn's serde form needs every non-optional field).
    #[serde(default = "default_optimizer")]
    pub optimizer: AdamConfig,
    /// Demos per batch `B`.
    pub batch_demos: usize,
    /// Frames sampled per demo `F`.
    pub frames_per_demo: usize,
    /// TCC temperature `T`.
    pub temperature: f32,
    pub tcc: TccVariant,
    pub lambda_rec: f32,
    pub recon: ReconWeights,
    pub activity: ActivityConfig,
    /// Node and edge features of the task's graphs.
    pub graph: GraphFeatures,
    pub augment: AugmentSettings,
    pub encoder: EncoderSettings,
    pub classifier: ClassifierSettings,
    /// Terminal bonus `β`.
    pub beta: f32,
    /// Fraction of successful demos held out for validation (`τ_c`, ρ).
    pub validation_fraction: f32,
    /// Loss log interval in steps.
    pub log_every: usize,
    /// `auto`: discover subtasks on the full-task model and train one model per subtask.
    pub subtasks: SubtaskMode,
    pub discovery: DiscoveryConfig,
    /// Encoder steps of each subtask model (default: `steps`).
    pub subtask_steps: Option<usize>,
    /// Training batches leave robot nodes out (they are masked, so the embeddings are the
    /// same); `false` pads every graph to the task's node budget, as serving does, and is
    /// there to measure the difference (BENCHMARKS).
    pub compact_batches: bool,
    /// The approach term (`crate::approach`; off by default).
    pub approach: ApproachSettings,
    /// The goal bonus's rest gate (`crate::rest`; off by default).
    pub rest: RestSettings,
    /// The goal's placement gate (`crate::placement`; off by default).
    pub placement: PlacementSettings,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SubtaskMode {
    #[default]
    Off,
    Auto,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: 2000,
            learning_rate: 1e-4,
            weight_decay: 1e-4,
            optimizer: default_optimizer(),
            batch_demos: 4,
            frames_per_demo: 40,
            temperature: 0.1,
            tcc: TccVariant::RegressionMse,
            lambda_rec: 0.5,
            recon: ReconWeights::default(),
            activity: ActivityConfig::default(),
            graph: GraphFeatures::default(),
            augment: AugmentSettings::default(),
            encoder: EncoderSettings::default(),
            classifier: ClassifierSettings::default(),
            beta: 5.0,
            validation_fraction: 0.2,
            log_every: 100,
            subtasks: SubtaskMode::Off,
            discovery: DiscoveryConfig::default(),
            subtask_steps: None,
            compact_batches: true,
            approach: ApproachSettings::default(),
            rest: RestSettings::default(),
            placement: PlacementSettings::default(),
        }
    }
}

/// burn's Adam defaults: β₁ 0.9, β₂ 0.999, ε 1e-5, no AMSGrad, no clipping.
fn default_optimizer() -> AdamConfig {
    AdamConfig::new()
}

impl TrainConfig {
    /// The optimizer every training stage uses: [`Self::optimizer`] with
    /// [`Self::weight_decay`].
    pub fn adam(&self) -> AdamConfig {
        self.optimizer
            .clone()
            .with_weight_decay(Some(WeightDecayConfig::new(self.weight_decay)))
    }

    /// This config with the approach term off (the robot-included variants).
    pub fn without_approach(&self) -> Self {
        let mut cfg = self.clone();
        cfg.approach.weight = 0.0;
        cfg
    }

    pub fn from_json(text: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(text)
    }

    pub fn validate(&self) -> Result<(), String> {
        let e = &self.encoder;
        if e.heads == 0 || !e.hidden.is_multiple_of(e.heads) {
            return Err(format!(
                "encoder.hidden ({}) must be a positive multiple of encoder.heads ({})",
                e.hidden, e.heads
            ));
        }
        if self.batch_demos < 2 {
            return Err("batch_demos must be at least 2 (TCC aligns pairs of demos)".into());
        }
        if self.frames_per_demo < 2 || self.steps == 0 {
            return Err("frames_per_demo must be >= 2 and steps >= 1".into());
        }
        if !(0.0..1.0).contains(&self.validation_fraction) {
            return Err("validation_fraction must be in [0, 1)".into());
        }
        if self.temperature <= 0.0 {
            return Err("temperature must be > 0".into());
        }
        let a = &self.augment;
        if !(0.0..=1.0).contains(&a.noise_probability)
            || a.center_sigma < 0.0
            || a.extent_sigma < 0.0
        {
            return Err("augment: noise_probability must be in [0, 1] and the sigmas >= 0".into());
        }
        if !(0.0 <= a.displace_min && a.displace_min <= a.displace_max && a.displace_lift >= 0.0) {
            return Err(
                "augment: need 0 <= displace_min <= displace_max and displace_lift >= 0".into(),
            );
        }
        if !(0.0 < a.raise_min && a.raise_min <= a.raise_max) {
            return Err("augment: need 0 < raise_min <= raise_max".into());
        }
        if a.encoder_raised > 0 && a.raised_copies == 0 {
            return Err("augment.encoder_raised needs raised_copies >= 1".into());
        }
        if !(a.encoder_margin >= 0.0 && a.encoder_weight >= 0.0) {
            return Err("augment: encoder_margin and encoder_weight must be >= 0".into());
        }
        if !(a.progress_margin >= 0.0 && a.progress_weight >= 0.0) {
            return Err("augment: progress_margin and progress_weight must be >= 0".into());
        }
        if !serde_json::to_value(&self.optimizer).is_ok_and(|v| v["weight_decay"].is_null()) {
            return Err("optimizer.weight_decay: set the top-level weight_decay instead".into());
        }
        if !(0.0..1.0).contains(&self.classifier.false_positive_rate) {
            return Err("classifier.false_positive_rate must be in [0, 1)".into());
        }
        if !(0.0..=1.0).contains(&self.classifier.failure_fraction) {
            return Err("classifier.failure_fraction must be in [0, 1]".into());
        }
        self.activity.validate()?;
        self.rest.validate()?;
        self.placement.validate()?;
        self.approach.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_centre_filter_is_bounded() {
        let at = |f: usize| {
            let text = format!(
                r#"{{"activity": {{"window": 40, "threshold": 0.3, "smoothing": 3, "alpha": 2.0, "filter_frames": {f}}}}}"#
            );
            TrainConfig::from_json(&text).unwrap().validate()
        };
        assert!(at(3).is_ok() && at(crate::activity::MAX_FILTER_FRAMES).is_ok());
        let e = at(crate::activity::MAX_FILTER_FRAMES + 1).unwrap_err();
        assert!(e.contains("activity.filter_frames"), "{e}");
    }

    #[test]
    fn raised_copies_need_a_positive_range_and_feed_the_encoder_only_when_made() {
        let at = |augment: &str| {
            TrainConfig::from_json(&format!(r#"{{"augment": {{{augment}}}}}"#))
                .unwrap()
                .validate()
        };
        assert!(at(r#""raised_copies": 3, "encoder_raised": 8"#).is_ok());
        let e = at(r#""encoder_raised": 8"#).unwrap_err();
        assert!(e.contains("encoder_raised"), "{e}");
        for range in [
            r#""raise_min": 0.0"#,
            r#""raise_min": 0.04, "raise_max": 0.03"#,
        ] {
            let e = at(range).unwrap_err();
            assert!(e.contains("raise_min"), "{range}: {e}");
        }
    }

    #[test]
    fn partial_file_overrides_defaults() {
        let c = TrainConfig::from_json(r#"{"steps": 10, "encoder": {"hidden": 64}, "tcc": {"regression_mse_var": {"lambda": 0.001}}}"#).unwrap();
        assert_eq!(c.steps, 10);
        assert_eq!(c.encoder.hidden, 64);
        assert_eq!(c.encoder.layers, 3);
        assert_eq!(c.lambda_rec, 0.5);
        assert!(matches!(c.tcc, TccVariant::RegressionMseVar { .. }));
        assert!(TrainConfig::from_json(r#"{"stepz": 1}"#).is_err());
    }

    /// Configs written before `optimizer` existed (the shipped models' manifests, the
    /// test configs) load with burn's Adam defaults, which is what training used then.
    #[test]
    fn configs_without_optimizer_load_with_the_adam_defaults() {
        let json = |c: &AdamConfig| serde_json::to_value(c).unwrap();
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
        let manifest: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(format!("{root}/models/stub-place1/1/manifest.json")).unwrap(),
        )
        .unwrap();
        let old = manifest["training"]["config"].clone();
        assert!(old.get("optimizer").is_none());
        let smoke =
            std::fs::read_to_string(format!("{root}/tests/configs/maniskill-smoke.json")).unwrap();
        for c in [
            serde_json::from_value::<TrainConfig>(old).unwrap(),
            TrainConfig::from_json(&smoke).unwrap(),
            TrainConfig::from_json("{}").unwrap(),
        ] {
            assert_eq!(json(&c.optimizer), json(&AdamConfig::new()));
            let built =
                AdamConfig::new().with_weight_decay(Some(WeightDecayConfig::new(c.weight_decay)));
            assert_eq!(json(&c.adam()), json(&built));
            assert!(c.validate().is_ok());
        }
        // Given, it round-trips; its weight decay belongs at the top level.
        let mut c = TrainConfig {
            optimizer: AdamConfig::new().with_beta_2(0.99),
            ..TrainConfig::default()
        };
        let back = TrainConfig::from_json(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(json(&back.optimizer), json(&c.optimizer));
        c.optimizer = AdamConfig::new().with_weight_decay(Some(WeightDecayConfig::new(0.1)));
        assert!(c.validate().is_err());
    }

    #[test]
    fn a_failure_fraction_outside_0_1_is_refused_naming_it() {
        for (f, ok) in [
            (0.0, true),
            (0.5, true),
            (1.0, true),
            (-0.1, false),
            (1.5, false),
        ] {
            let mut c = TrainConfig::default();
            c.classifier.failure_fraction = f;
            match c.validate() {
                Ok(()) => assert!(ok, "{f} accepted"),
                Err(e) => assert!(!ok && e.contains("classifier.failure_fraction"), "{f}: {e}"),
            }
        }
    }
}
