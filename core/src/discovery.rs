//! Subtask discovery from the learned reward's profile (DESIGN 2.6, paper §3.3), and the
//! UVD-style baseline (Zhang et al. 2024) for comparison.
//!
//! GORDON: each demo's dense reward is resampled to normalised time, smoothed and
//! differentiated; significant increases are gradient peaks whose prominence, relative to
//! the profile's range, passes a threshold. An increase ends where the gradient has fallen
//! back to a fraction of its peak: that is the candidate subtask boundary. The increase that
//! ends with the demo is the task's own completion, not a boundary. The number of subtasks
//! `M` is the median transition count + 1; each demo keeps its own `M − 1` strongest.

use serde::{Deserialize, Serialize};

use crate::dataset::Episode;
use crate::reward::{dense_reward, RewardModel};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiscoveryConfig {
    /// Samples of the common normalised time axis.
    pub resolution: usize,
    /// Gaussian smoothing σ, in normalised time.
    pub smoothing: f32,
    /// Minimum prominence of a gradient peak, in profile ranges per unit normalised time.
    pub prominence: f32,
    /// Minimum segment length, in normalised time (also the margin to the demo's ends).
    pub min_segment: f32,
    /// An increase ends where the profile levels off: |gradient| below this fraction of
    /// the peak for `plateau` normalised time.
    pub end_level: f32,
    pub plateau: f32,
}

impl Default for DiscoveryConfig {
    fn default() -> Self {
        Self {
            resolution: 200,
            smoothing: 0.015,
            prominence: 0.3,
            min_segment: 0.1,
            end_level: 0.05,
            plateau: 0.03,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UvdConfig {
    /// RBF (Gaussian) kernel bandwidth over time, as a fraction of the demo length.
    pub bandwidth: f32,
    /// Minimum interval between subgoals, as a fraction of the demo length.
    pub min_interval: f32,
}

impl Default for UvdConfig {
    fn default() -> Self {
        Self {
            bandwidth: 0.02,
            min_interval: 0.1,
        }
    }
}

/// One detected increase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Where the increase ends (the boundary), normalised time.
    pub time: f32,
    /// Prominence of its gradient peak (profile ranges per unit time).
    pub strength: f32,
}

/// A demo's segmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSegmentation {
    pub episode: String,
    pub frames: usize,
    /// Every significant transition found in this demo.
    pub detected: Vec<Transition>,
    /// The demo's `M − 1` boundaries, normalised time, increasing.
    pub boundaries: Vec<f32>,
    /// The same as frame indices: segment m is `[b_{m−1}, b_m]`.
    pub boundary_frames: Vec<usize>,
    /// Annotated stage endings (normalised), when the demo carries stage predicates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub annotated: Option<Vec<f32>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quality {
    /// Fraction of demos whose own transition count + 1 equals their number of stages.
    pub count_accuracy: f64,
    /// Mean |detected − annotated| over the interior boundaries, normalised time (demos
    /// whose stage count equals M).
    pub mean_abs_boundary_error: Option<f64>,
    pub annotated_demos: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Discovery {
    pub method: String,
    /// Number of subtasks M.
    pub subtasks: usize,
    pub demos: Vec<DemoSegmentation>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quality: Option<Quality>,
}

/// Linear resampling of `y` (frames 0..n−1) to `r` points of normalised time.
pub fn resample(y: &[f64], r: usize) -> Vec<f64> {
    let n = y.len();
    if n == 1 {
        return vec![y[0]; r];
    }
    (0..r)
        .map(|k| {
            let x = k as f64 / (r - 1) as f64 * (n - 1) as f64;
            let i = (x.floor() as usize).min(n - 2);
            let f = x - i as f64;
            y[i] * (1.0 - f) + y[i + 1] * f
        })
        .collect()
}

/// Gaussian smoothing with edge-replicating padding; `sigma` in samples.
pub fn gaussian_smooth(y: &[f64], sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return y.to_vec();
    }
    let half = (3.0 * sigma).ceil() as isize;
    let w: Vec<f64> = (-half..=half)
        .map(|k| (-(k as f64).powi(2) / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f64 = w.iter().sum();
    let n = y.len() as isize;
    (0..n)
        .map(|i| {
            (-half..=half)
                .zip(&w)
                .map(|(k, wk)| wk * y[(i + k).clamp(0, n - 1) as usize])
                .sum::<f64>()
                / total
        })
        .collect()
}

/// Central-difference gradient per unit of the axis spacing `dt`.
pub fn gradient(y: &[f64], dt: f64) -> Vec<f64> {
    let n = y.len();
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            if a == b {
                0.0
            } else {
                (y[b] - y[a]) / ((b - a) as f64 * dt)
            }
        })
        .collect()
}

/// Local maxima with their prominence (as scipy.signal.peak_prominences defines it).
pub fn peaks_with_prominence(y: &[f64]) -> Vec<(usize, f64)> {
    let n = y.len();
    let mut out = Vec::new();
    let mut i = 1;
    while i + 1 < n {
        if y[i] > y[i - 1] {
            // Plateaus: extend to the right while equal, take the middle.
            let mut j = i;
            while j + 1 < n && y[j + 1] == y[i] {
                j += 1;
            }
            if j + 1 < n && y[j + 1] < y[i] {
                let peak = (i + j) / 2;
                let h = y[peak];
                let mut left_min = h;
                let mut k = peak;
                while k > 0 && y[k - 1] <= h {
                    k -= 1;
                    left_min = left_min.min(y[k]);
                }
                let mut right_min = h;
                let mut k = peak;
                while k + 1 < n && y[k + 1] <= h {
                    k += 1;
                    right_min = right_min.min(y[k]);
                }
                out.push((peak, h - left_min.max(right_min)));
            }
            i = j + 1;
        } else {
            i += 1;
        }
    }
    out
}

/// Candidate transitions of one profile (before the prominence threshold), strongest first.
fn candidates(profile: &[f64], cfg: &DiscoveryConfig) -> Vec<Transition> {
    let r = cfg.resolution.max(8);
    let p = gaussian_smooth(&resample(profile, r), cfg.smoothing as f64 * (r - 1) as f64);
    let range = p.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
        - p.iter().cloned().fold(f64::INFINITY, f64::min);
    let g: Vec<f64> = gradient(&p, 1.0 / (r - 1) as f64)
        .into_iter()
        .map(|v| v / range.max(1e-9))
        .collect();
    let mut out: Vec<Transition> = peaks_with_prominence(&g)
        .into_iter()
        .filter(|&(i, _)| g[i] > 0.0)
        .map(|(i, prom)| {
            let level = cfg.end_level as f64 * g[i];
            let w = ((cfg.plateau * (r - 1) as f32).round() as usize).max(1);
            let end = (i..r)
                .find(|&k| g[k..(k + w).min(r)].iter().all(|v| v.abs() <= level))
                .unwrap_or(r - 1);
            Transition {
                time: end as f32 / (r - 1) as f32,
                strength: prom as f32,
            }
        })
        .collect();
    out.sort_by(|a, b| b.strength.total_cmp(&a.strength));
    out
}

/// Greedy by strength: keeps transitions at least `min_segment` from each other and from
/// both ends of the demo.
fn spaced(cands: &[Transition], min_segment: f32, limit: usize) -> Vec<Transition> {
    let mut kept: Vec<Transition> = Vec::new();
    for c in cands {
        if kept.len() >= limit {
            break;
        }
        let clear = c.time >= min_segment
            && c.time <= 1.0 - min_segment
            && kept.iter().all(|k| (k.time - c.time).abs() >= min_segment);
        if clear {
            kept.push(*c);
        }
    }
    kept
}

fn median_count(counts: &[usize]) -> usize {
    let mut c = counts.to_vec();
    c.sort_unstable();
    if c.is_empty() {
        return 0;
    }
    let n = c.len();
    if n % 2 == 1 {
        c[n / 2]
    } else {
        ((c[n / 2 - 1] + c[n / 2]) as f64 / 2.0).round() as usize
    }
}

fn to_frames(times: &[f32], frames: usize) -> Vec<usize> {
    times
        .iter()
        .map(|t| (t * (frames.max(2) - 1) as f32).round() as usize)
        .collect()
}

/// GORDON discovery on dense reward profiles `(episode, r̃ per frame)`.
pub fn discover(profiles: &[(String, Vec<f64>)], cfg: &DiscoveryConfig) -> Discovery {
    discover_with(profiles, cfg, None)
}

/// As [`discover`], with `M` given instead of taken by consensus (to segment held-out demos
/// with the training demos' M).
pub fn discover_with(
    profiles: &[(String, Vec<f64>)],
    cfg: &DiscoveryConfig,
    count: Option<usize>,
) -> Discovery {
    let cands: Vec<Vec<Transition>> = profiles.iter().map(|(_, p)| candidates(p, cfg)).collect();
    let detected: Vec<Vec<Transition>> = cands
        .iter()
        .map(|c| {
            let significant: Vec<Transition> = c
                .iter()
                .copied()
                .filter(|t| t.strength >= cfg.prominence)
                .collect();
            let mut d = spaced(&significant, cfg.min_segment, usize::MAX);
            d.sort_by(|a, b| a.time.total_cmp(&b.time));
            d
        })
        .collect();
    let m = count
        .unwrap_or_else(|| median_count(&detected.iter().map(Vec::len).collect::<Vec<_>>()) + 1)
        .max(1);
    let demos = profiles
        .iter()
        .zip(cands.iter().zip(detected))
        .map(|((ep, p), (c, det))| {
            // Own M − 1 strongest; below the threshold only if the demo has too few.
            let mut own = spaced(c, cfg.min_segment, m - 1);
            own.sort_by(|a, b| a.time.total_cmp(&b.time));
            let boundaries: Vec<f32> = own.iter().map(|t| t.time).collect();
            DemoSegmentation {
                episode: ep.clone(),
                frames: p.len(),
                detected: det,
                boundary_frames: to_frames(&boundaries, p.len()),
                boundaries,
                annotated: None,
            }
        })
        .collect();
    Discovery {
        method: "gordon".into(),
        subtasks: m,
        demos,
        quality: None,
    }
}

/// UVD-style baseline on per-frame embeddings `(episode, z_t)`: distance to the current
/// goal frame, RBF-smoothed over time; walking back from the goal, the first local maximum
/// (where the distance stops decreasing towards the goal) at least `min_interval` before
/// it becomes the next subgoal.
pub fn discover_uvd(embeddings: &[(String, Vec<Vec<f32>>)], cfg: &UvdConfig) -> Discovery {
    let detected: Vec<(String, usize, Vec<f32>)> = embeddings
        .iter()
        .map(|(ep, z)| {
            let n = z.len();
            let min_gap = ((cfg.min_interval * n as f32).round() as usize).max(1);
            let sigma = (cfg.bandwidth * n as f32) as f64;
            let mut goal = n - 1;
            let mut subgoals = Vec::new();
            while goal > min_gap {
                let d: Vec<f64> = z[..=goal]
                    .iter()
                    .map(|v| {
                        v.iter()
                            .zip(&z[goal])
                            .map(|(a, b)| ((a - b) * (a - b)) as f64)
                            .sum::<f64>()
                            .sqrt()
                    })
                    .collect();
                let d = gaussian_smooth(&d, sigma);
                let found = (1..=goal - min_gap)
                    .rev()
                    .find(|&t| d[t - 1] < d[t] && d[t] >= d[t + 1]);
                match found {
                    Some(t) if t >= min_gap => {
                        subgoals.push(t as f32 / (n - 1) as f32);
                        goal = t;
                    }
                    _ => break,
                }
            }
            subgoals.reverse();
            (ep.clone(), n, subgoals)
        })
        .collect();
    let m = median_count(&detected.iter().map(|d| d.2.len()).collect::<Vec<_>>()) + 1;
    let demos = detected
        .into_iter()
        .map(|(episode, frames, times)| {
            // Keep the M − 1 subgoals nearest the goal (found first walking back).
            let boundaries: Vec<f32> = times.iter().rev().take(m - 1).rev().copied().collect();
            DemoSegmentation {
                episode,
                frames,
                detected: times
                    .iter()
                    .map(|&time| Transition {
                        time,
                        strength: 0.0,
                    })
                    .collect(),
                boundary_frames: to_frames(&boundaries, frames),
                boundaries,
                annotated: None,
            }
        })
        .collect();
    Discovery {
        method: "uvd".into(),
        subtasks: m,
        demos,
        quality: None,
    }
}

/// Normalised stage endings of a demo from its per-frame stage predicates: the first frame
/// each stage holds, in order, without the last (which ends the demo).
pub fn annotated_endings(stages: &[&std::collections::BTreeMap<String, bool>]) -> Option<Vec<f32>> {
    let n = stages.len();
    let names: Vec<&String> = stages.first()?.keys().collect();
    if names.is_empty() || n < 2 {
        return None;
    }
    let mut ends: Vec<f32> = names
        .iter()
        .filter_map(|name| {
            stages
                .iter()
                .position(|s| s.get(*name).copied().unwrap_or(false))
                .map(|t| t as f32 / (n - 1) as f32)
        })
        .collect();
    if ends.len() != names.len() {
        return None; // a stage never held: not a complete demonstration
    }
    ends.sort_by(f32::total_cmp);
    ends.pop();
    Some(ends)
}

impl Discovery {
    /// Scores the segmentation against annotated stage endings (set on each demo).
    pub fn score(&mut self) {
        let annotated: Vec<&DemoSegmentation> = self
            .demos
            .iter()
            .filter(|d| d.annotated.is_some())
            .collect();
        if annotated.is_empty() {
            self.quality = None;
            return;
        }
        let correct = annotated
            .iter()
            .filter(|d| d.detected.len() == d.annotated.as_ref().unwrap().len())
            .count();
        let mut errs = Vec::new();
        for d in &annotated {
            let a = d.annotated.as_ref().unwrap();
            if a.len() == self.subtasks - 1 && d.boundaries.len() == a.len() {
                errs.extend(
                    d.boundaries
                        .iter()
                        .zip(a)
                        .map(|(x, y)| (x - y).abs() as f64),
                );
            }
        }
        self.quality = Some(Quality {
            count_accuracy: correct as f64 / annotated.len() as f64,
            mean_abs_boundary_error: (!errs.is_empty())
                .then(|| errs.iter().sum::<f64>() / errs.len() as f64),
            annotated_demos: annotated.len(),
        });
    }
}

/// Which segmentation to run.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    Gordon(DiscoveryConfig),
    Uvd(UvdConfig),
}

/// Dense reward profiles `r̃ = −s‖z − z_g‖` of episodes under a model.
pub fn profiles(model: &RewardModel, episodes: &[&Episode]) -> Vec<(String, Vec<f64>)> {
    let scale = model.params.distance_scale as f64;
    episodes
        .iter()
        .map(|e| {
            (
                e.id.clone(),
                model
                    .score_episode(e)
                    .iter()
                    .map(|s| dense_reward(scale, s.distance as f64))
                    .collect(),
            )
        })
        .collect()
}

/// Segments episodes into a given number of subtasks (each keeps its own strongest boundaries).
pub fn run_with_count(
    model: &RewardModel,
    episodes: &[&Episode],
    cfg: &DiscoveryConfig,
    count: usize,
) -> Discovery {
    let mut d = discover_with(&profiles(model, episodes), cfg, Some(count));
    annotate(&mut d, episodes);
    d
}

fn annotate(d: &mut Discovery, episodes: &[&Episode]) {
    for (seg, ep) in d.demos.iter_mut().zip(episodes) {
        let stages: Vec<_> = ep.frames.iter().map(|f| &f.stages).collect();
        seg.annotated = annotated_endings(&stages);
    }
    d.score();
}

/// Runs a method on the successful demos of a dataset with a full-task model, and scores it
/// against the demos' stage annotations when they have them.
pub fn run(model: &RewardModel, episodes: &[&Episode], method: &Method) -> Discovery {
    let mut d = match method {
        Method::Gordon(cfg) => discover(&profiles(model, episodes), cfg),
        Method::Uvd(cfg) => {
            let z: Vec<(String, Vec<Vec<f32>>)> = episodes
                .iter()
                .map(|e| (e.id.clone(), model.embed_trajectory(e)))
                .collect();
            discover_uvd(&z, cfg)
        }
    };
    annotate(&mut d, episodes);
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A staircase: flat, rise, flat, rise, flat, rise (ending at the demo's end).
    fn staircase(n: usize, rises: &[(f64, f64)]) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let t = i as f64 / (n - 1) as f64;
                -1.0 + rises
                    .iter()
                    .map(|&(a, b)| ((t - a) / (b - a)).clamp(0.0, 1.0) / rises.len() as f64)
                    .sum::<f64>()
            })
            .collect()
    }

    #[test]
    fn finds_the_ends_of_the_rises_but_not_the_final_one() {
        let rises = [(0.2, 0.33), (0.5, 0.66), (0.85, 1.0)];
        let profiles: Vec<(String, Vec<f64>)> = (0..5)
            .map(|k| (format!("d{k}"), staircase(150 + 10 * k, &rises)))
            .collect();
        let d = discover(&profiles, &DiscoveryConfig::default());
        assert_eq!(d.subtasks, 3);
        for demo in &d.demos {
            assert_eq!(demo.boundaries.len(), 2);
            assert!(
                (demo.boundaries[0] - 0.33).abs() < 0.03,
                "{:?}",
                demo.boundaries
            );
            assert!(
                (demo.boundaries[1] - 0.66).abs() < 0.03,
                "{:?}",
                demo.boundaries
            );
        }
    }

    #[test]
    fn a_single_rise_is_one_subtask_and_noise_is_not_a_transition() {
        let mut p = staircase(120, &[(0.3, 1.0)]);
        for (i, v) in p.iter_mut().enumerate() {
            *v += 0.003 * ((i * 7919) % 13) as f64 / 13.0;
        }
        let d = discover(&[("a".into(), p)], &DiscoveryConfig::default());
        assert_eq!(d.subtasks, 1);
        assert!(d.demos[0].boundaries.is_empty());
    }

    #[test]
    fn prominence_matches_the_definition() {
        let y = [0.0, 2.0, 1.0, 3.0, 0.5, 0.0];
        let p = peaks_with_prominence(&y);
        assert_eq!(p, vec![(1, 1.0), (3, 3.0)]);
    }

    #[test]
    fn uvd_splits_at_distance_maxima() {
        // First away from the final frame (0,1), to (1,0), then straight to it: the distance
        // to the goal peaks at t = 0.5, one subgoal there.
        let n = 101;
        let z: Vec<Vec<f32>> = (0..n)
            .map(|i| {
                let t = i as f32 / (n - 1) as f32;
                if t < 0.5 {
                    vec![2.0 * t, 0.0]
                } else {
                    vec![2.0 * (1.0 - t), 2.0 * (t - 0.5)]
                }
            })
            .collect();
        let d = discover_uvd(&[("a".into(), z)], &UvdConfig::default());
        assert_eq!(d.subtasks, 2, "{:?}", d.demos[0].detected);
        assert!(
            (d.demos[0].boundaries[0] - 0.5).abs() < 0.06,
            "{:?}",
            d.demos[0].boundaries
        );
    }

    #[test]
    fn annotated_endings_and_score() {
        let mk = |a: bool, b: bool| {
            [("a".to_string(), a), ("b".to_string(), b)]
                .into_iter()
                .collect::<std::collections::BTreeMap<_, _>>()
        };
        let frames = [
            mk(false, false),
            mk(true, false),
            mk(true, false),
            mk(true, false),
            mk(true, true),
        ];
        let refs: Vec<_> = frames.iter().collect();
        assert_eq!(annotated_endings(&refs), Some(vec![0.25]));
    }
}
