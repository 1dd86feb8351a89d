//! Detection noise for the robustness number (DESIGN 2.8): on every frame, each object's
//! centre moves by `N(0, σ_c)` per axis and each half extent is scaled by `1 + N(0, σ_s)`
//! (the factor clamped to stay positive). Seeded: the noise of an episode depends only on
//! the seed and the episode id, so a report is bit-for-bit reproducible.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, ObjectBox};

/// Smallest half-extent scale factor: a positive extent stays positive however large `σ_s`.
pub const MIN_SCALE_FACTOR: f32 = 1e-3;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DetectionNoise {
    /// Centre noise σ per axis, in the dataset's units (1 cm in DESIGN 2.8).
    pub center_sigma: f32,
    /// Half-extent relative scale noise σ per axis (5 % in DESIGN 2.8).
    pub scale_sigma: f32,
    pub seed: u64,
    /// Robot boxes are perturbed too (true, DESIGN 2.8's every box); false: they are as
    /// given, as from the arm's own kinematics. Their draws are made either way, so the
    /// other boxes' noise is the same.
    #[serde(default = "every_box")]
    pub robots: bool,
}

fn every_box() -> bool {
    true
}

impl Default for DetectionNoise {
    fn default() -> Self {
        Self {
            center_sigma: 0.01,
            scale_sigma: 0.05,
            seed: 0,
            robots: true,
        }
    }
}

/// A standard normal draw (Box–Muller, one value per call so the stream is simple to follow).
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// FNV-1a: a stable hash of an episode id (the RNG stream of its noise).
fn stable_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

impl DetectionNoise {
    /// The RNG of one episode's noise.
    pub fn episode_rng(&self, episode: &str) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(stable_hash(episode));
        rng
    }

    /// Perturbs one frame's boxes in place (centres first, then extents, object by object).
    pub fn perturb(&self, objects: &mut [ObjectBox], rng: &mut ChaCha8Rng) {
        for o in objects {
            let keep = o.robot && !self.robots;
            for c in o.center.iter_mut() {
                let d = self.center_sigma * standard_normal(rng) as f32;
                if !keep {
                    *c += d;
                }
            }
            for h in o.half_extents.iter_mut() {
                let factor =
                    (1.0 + self.scale_sigma * standard_normal(rng) as f32).max(MIN_SCALE_FACTOR);
                if !keep {
                    *h *= factor;
                }
            }
        }
    }

    /// A copy of `data` with every frame of every episode perturbed.
    pub fn apply(&self, data: &Dataset) -> Dataset {
        let mut out = data.clone();
        for ep in &mut out.episodes {
            let mut rng = self.episode_rng(&ep.id);
            for f in &mut ep.frames {
                self.perturb(&mut f.objects, &mut rng);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::dataset::{DatasetFrame, Episode};

    fn dataset(episodes: usize, frames: usize) -> Dataset {
        let obj = |id: &str, robot| ObjectBox {
            id: id.into(),
            class: id.into(),
            robot,
            center: vec![0.5, -0.25, 0.1],
            half_extents: vec![0.02, 0.03, 0.04],
            orientation: vec![],
        };
        let episodes = (0..episodes)
            .map(|e| Episode {
                id: format!("ep-{e}"),
                source: PathBuf::from("x.jsonl"),
                success: true,
                frames: (0..frames)
                    .map(|t| DatasetFrame {
                        episode: format!("ep-{e}"),
                        step: t as u64,
                        objects: vec![obj("cube", false), obj("hand", true)],
                        stages: Default::default(),
                        success: None,
                    })
                    .collect(),
            })
            .collect();
        Dataset {
            episodes,
            box_dim: 3,
        }
    }

    fn flat(d: &Dataset) -> Vec<f32> {
        d.episodes
            .iter()
            .flat_map(|e| &e.frames)
            .flat_map(|f| &f.objects)
            .flat_map(|o| o.center.iter().chain(&o.half_extents))
            .copied()
            .collect()
    }

    #[test]
    fn noise_is_deterministic_per_seed_and_per_episode() {
        let d = dataset(3, 20);
        let n = DetectionNoise::default();
        let a = n.apply(&d);
        assert_eq!(flat(&a), flat(&n.apply(&d)), "same seed, same noise");
        assert_ne!(
            flat(&a),
            flat(&DetectionNoise { seed: 1, ..n }.apply(&d)),
            "another seed, other noise"
        );
        assert_ne!(flat(&a), flat(&d));
        // An episode's noise depends on its id only, not on its neighbours.
        let mut one = d.clone();
        one.episodes.drain(..2);
        assert_eq!(
            flat(&n.apply(&one)),
            flat(&DetectionNoise::default().apply(&d))[flat(&d).len() / 3 * 2..].to_vec()
        );
        // Distinct episodes get distinct noise.
        assert_ne!(
            a.episodes[0].frames[0].objects,
            a.episodes[1].frames[0].objects
        );
        // Metadata is untouched.
        assert!(a.episodes[0].frames[3].objects[1].robot);
        assert_eq!(a.episodes[0].frames[3].step, 3);
    }

    #[test]
    fn noise_statistics_match_the_sigmas() {
        let d = dataset(20, 250);
        let n = DetectionNoise {
            center_sigma: 0.01,
            scale_sigma: 0.05,
            seed: 7,
            robots: true,
        };
        let noisy = n.apply(&d);
        let (mut dc, mut ds) = (vec![], vec![]);
        for (e0, e1) in d.episodes.iter().zip(&noisy.episodes) {
            for (f0, f1) in e0.frames.iter().zip(&e1.frames) {
                for (o0, o1) in f0.objects.iter().zip(&f1.objects) {
                    dc.extend(
                        o0.center
                            .iter()
                            .zip(&o1.center)
                            .map(|(a, b)| (b - a) as f64),
                    );
                    ds.extend(
                        o0.half_extents
                            .iter()
                            .zip(&o1.half_extents)
                            .map(|(a, b)| (b / a - 1.0) as f64),
                    );
                }
            }
        }
        let stats = |x: &[f64]| {
            let m = x.iter().sum::<f64>() / x.len() as f64;
            (
                m,
                (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt(),
            )
        };
        let ((mc, sc), (ms, ss)) = (stats(&dc), stats(&ds));
        assert_eq!(dc.len(), 30_000);
        assert!(
            mc.abs() < 3e-4 && (sc - 0.01).abs() < 3e-4,
            "centre noise mean {mc}, sd {sc}"
        );
        assert!(
            ms.abs() < 1.5e-3 && (ss - 0.05).abs() < 1.5e-3,
            "scale noise mean {ms}, sd {ss}"
        );
        // Roughly Gaussian: about 68 % within one σ.
        let within = dc.iter().filter(|v| v.abs() < 0.01).count() as f64 / dc.len() as f64;
        assert!((within - 0.6827).abs() < 0.015, "{within}");
    }

    #[test]
    fn half_extents_stay_positive_under_huge_scale_noise() {
        let d = dataset(4, 100);
        let noisy = DetectionNoise {
            center_sigma: 0.0,
            scale_sigma: 3.0,
            seed: 3,
            robots: true,
        }
        .apply(&d);
        let h: Vec<f32> = noisy
            .episodes
            .iter()
            .flat_map(|e| &e.frames)
            .flat_map(|f| &f.objects)
            .flat_map(|o| o.half_extents.clone())
            .collect();
        assert!(h.iter().all(|v| *v > 0.0 && v.is_finite()));
        assert!(
            h.iter().any(|v| *v < 0.02 * 0.01),
            "the clamp was exercised"
        );
        // Zero centre noise leaves centres exactly as they were.
        assert_eq!(
            noisy.episodes[0].frames[9].objects[0].center,
            d.episodes[0].frames[9].objects[0].center
        );
    }

    #[test]
    fn robot_boxes_can_be_left_exact_without_changing_the_others_noise() {
        let d = dataset(2, 5);
        let every = DetectionNoise::default().apply(&d);
        let objects_only = DetectionNoise {
            robots: false,
            ..Default::default()
        }
        .apply(&d);
        for ((a, b), c) in every
            .episodes
            .iter()
            .zip(&objects_only.episodes)
            .zip(&d.episodes)
        {
            for ((fa, fb), fc) in a.frames.iter().zip(&b.frames).zip(&c.frames) {
                assert_eq!(fa.objects[0], fb.objects[0], "the cube's noise is the same");
                assert_ne!(fa.objects[0], fc.objects[0], "the cube is perturbed");
                assert_eq!(fb.objects[1], fc.objects[1], "the hand is as given");
                assert_ne!(
                    fa.objects[1], fc.objects[1],
                    "by default the hand is perturbed"
                );
            }
        }
    }
}
