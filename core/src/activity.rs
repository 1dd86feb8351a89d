//! Object activity (paper eq. 3, DESIGN 2.2).
//!
//! `active_{t,i} = 1[‖c_t − c_{t−k}‖ / diag_t > τ]`, compared with the object's first frame
//! while it has fewer than `k` frames of history; an object turns active only after the
//! criterion held for `m` consecutive frames, and then stays active for the episode.
//! With `average = a > 1` both ends of the comparison are means of `a` consecutive centres
//! (`c̄_t` of frames `t−a+1..t`, against `c̄_{t−k}`), which divides a detector's jitter by
//! `√a`: σ = 1 cm of centre noise is far above `τ·diag` for small `τ`, so noisy detections
//! need both a larger `τ` and averaging. Per object the state is a ring of its last
//! `k + a` centres, allocated once.
//!
//! With `filter_frames = f ≥ 2` the graph reads each non-robot object's centre as the mean
//! of its last `f` detected centres ([`EpisodeActivity::filtered`]): a detector's jitter
//! reaches the encoder divided by `√f`, at the cost of `(f − 1) / 2` frames of lag while an
//! object moves (none at rest, where the goal is judged). Off (0 or 1, the paper), the graph
//! reads the detections as they are.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::dataset::ObjectBox;
use crate::rest::SceneMotion;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActivityConfig {
    /// Temporal window `k` in frames.
    pub window: usize,
    /// Threshold `τ` on displacement / box diagonal.
    pub threshold: f32,
    /// Consecutive frames `m` the criterion must hold before an object turns active.
    pub smoothing: usize,
    /// Pooling weight `α` of active objects.
    pub alpha: f32,
    /// Centres averaged at each end of the comparison (1 = the paper's criterion).
    #[serde(default = "one")]
    pub average: usize,
    /// The graph reads each non-robot centre as the mean of its last `filter_frames`
    /// centres (0 or 1: as detected).
    #[serde(default, skip_serializing_if = "is_off")]
    pub filter_frames: usize,
}

fn one() -> usize {
    1
}

fn is_off(frames: &usize) -> bool {
    *frames <= 1
}

/// The longest centre filter: a served episode keeps this many centres per object.
pub const MAX_FILTER_FRAMES: usize = 64;

impl ActivityConfig {
    /// Centres each object's track keeps: `max(k + a, f)`.
    pub fn ring_len(&self) -> usize {
        (self.window.max(1) + self.average.max(1)).max(self.filter_frames)
    }

    /// Whether the graph reads filtered centres.
    pub fn filters(&self) -> bool {
        self.filter_frames > 1
    }

    /// The settings a config file or a bundle may hold.
    pub fn validate(&self) -> Result<(), String> {
        if self.average == 0 {
            return Err("activity.average must be >= 1".into());
        }
        if self.filter_frames > MAX_FILTER_FRAMES {
            return Err(format!(
                "activity.filter_frames must be at most {MAX_FILTER_FRAMES} (got {})",
                self.filter_frames
            ));
        }
        Ok(())
    }
}

impl Default for ActivityConfig {
    fn default() -> Self {
        Self {
            window: 40,
            threshold: 0.005,
            smoothing: 3,
            alpha: 2.0,
            average: 1,
            filter_frames: 0,
        }
    }
}

/// History of one object id.
#[derive(Debug, Clone)]
struct Track {
    /// The last `max(k + a, f)` centres (`k` the window, `a` the averaging length, `f` the
    /// filter's).
    ring: Box<[[f32; 3]]>,
    window: usize,
    average: usize,
    /// Frames observed so far.
    seen: usize,
    /// Consecutive frames the criterion held.
    run: usize,
    active: bool,
}

impl Track {
    fn new(cfg: &ActivityConfig) -> Self {
        let (window, average) = (cfg.window.max(1), cfg.average.max(1));
        Self {
            ring: vec![[0.0; 3]; cfg.ring_len()].into_boxed_slice(),
            window,
            average,
            seen: 0,
            run: 0,
            active: false,
        }
    }

    /// Mean of the `a` centres ending at frame `t` (fewer at the start of the episode).
    fn mean_ending_at(&self, t: usize) -> [f32; 3] {
        self.mean_of(t, self.average)
    }

    /// Mean of the `n` centres ending at frame `t` (fewer at the start of the episode).
    fn mean_of(&self, t: usize, n: usize) -> [f32; 3] {
        let from = (t + 1).saturating_sub(n.max(1));
        let mut m = [0.0f32; 3];
        for f in from..=t {
            let c = self.ring[f % self.ring.len()];
            for (mv, cv) in m.iter_mut().zip(c) {
                *mv += cv;
            }
        }
        m.map(|v| v / (t + 1 - from) as f32)
    }

    /// Returns (active, moved since the previous frame).
    fn observe(&mut self, cfg: &ActivityConfig, center: [f32; 3], diag: f32) -> (bool, bool) {
        let dist = |a: [f32; 3], b: [f32; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let t = self.seen;
        self.ring[t % self.ring.len()] = center;
        self.seen += 1;
        let (k, a) = (self.window, self.average);
        let now = self.mean_ending_at(t);
        let stepped =
            t > 0 && dist(now, self.mean_ending_at(t - 1)) / diag.max(1e-9) > cfg.threshold;
        // c̄_{t−k}; before k frames of history, the mean of the first a frames.
        let reference = self.mean_ending_at(t.saturating_sub(k).max(a - 1).min(t));
        let moved = t > 0 && dist(now, reference) / diag.max(1e-9) > cfg.threshold;
        self.run = if moved { self.run + 1 } else { 0 };
        if self.run >= cfg.smoothing.max(1) {
            self.active = true;
        }
        (self.active, stepped)
    }
}

/// Activity state of one episode, keyed by object id.
#[derive(Debug, Clone)]
pub struct EpisodeActivity {
    cfg: ActivityConfig,
    tracks: HashMap<String, Track>,
    /// Whether a non-robot object moved (by more than `τ` of its diagonal) since the
    /// previous frame, as of the last observed frame.
    moving: bool,
    /// The robot's motion, for the rest gate.
    motion: SceneMotion,
}

impl EpisodeActivity {
    pub fn new(cfg: ActivityConfig) -> Self {
        Self {
            cfg,
            tracks: HashMap::new(),
            moving: false,
            motion: SceneMotion::default(),
        }
    }

    /// With room for `objects` tracks, so a served episode's map is allocated once.
    pub fn with_capacity(cfg: ActivityConfig, objects: usize) -> Self {
        Self {
            cfg,
            tracks: HashMap::with_capacity(objects),
            moving: false,
            motion: SceneMotion::default(),
        }
    }

    pub fn config(&self) -> &ActivityConfig {
        &self.cfg
    }

    /// Distinct non-robot object ids tracked so far.
    pub fn tracks(&self) -> usize {
        self.tracks.len()
    }

    /// Whether `id` already has a track.
    pub fn knows(&self, id: &str) -> bool {
        self.tracks.contains_key(id)
    }

    /// False while some non-robot object is still moving: the scene is at rest.
    pub fn moving(&self) -> bool {
        self.moving
    }

    /// The rest gate's motion `m_t` as of the last observed frame ([`crate::rest`]).
    pub fn motion(&self) -> f32 {
        self.motion.motion()
    }

    /// Feeds one frame (objects already validated); writes each object's activity to `out`.
    /// Robot objects are reported inactive (their pooling weight is 0 regardless).
    pub fn observe(&mut self, objects: &[ObjectBox], out: &mut Vec<bool>) {
        out.clear();
        self.moving = false;
        self.motion.observe(objects);
        for o in objects {
            if o.robot {
                out.push(false);
                continue;
            }
            let mut c = [0.0f32; 3];
            let mut h2 = 0.0f32;
            for (k, v) in o.center.iter().take(3).enumerate() {
                c[k] = *v;
                h2 += o.half_extents[k] * o.half_extents[k];
            }
            let diag = 2.0 * h2.sqrt();
            let track = match self.tracks.get_mut(&o.id) {
                Some(t) => t,
                None => self
                    .tracks
                    .entry(o.id.clone())
                    .or_insert_with(|| Track::new(&self.cfg)),
            };
            let (active, stepped) = track.observe(&self.cfg, c, diag);
            self.moving |= stepped;
            out.push(active);
        }
    }

    /// The last observed frame `objects` as the graph reads it: with the filter on, a copy
    /// in `scratch` with every non-robot centre replaced by the mean of its track's last
    /// `filter_frames` centres; else `objects` itself. `scratch`'s allocations are reused from
    /// frame to frame.
    pub fn filtered<'o>(
        &self,
        objects: &'o [ObjectBox],
        scratch: &'o mut Vec<ObjectBox>,
    ) -> &'o [ObjectBox] {
        if !self.cfg.filters() {
            return objects;
        }
        scratch.truncate(objects.len());
        for (o, s) in scratch.iter_mut().zip(objects) {
            o.clone_from(s);
        }
        let have = scratch.len();
        scratch.extend_from_slice(&objects[have..]);
        for o in scratch.iter_mut().filter(|o| !o.robot) {
            if let Some(track) = self.tracks.get(&o.id).filter(|t| t.seen > 0) {
                let mean = track.mean_of(track.seen - 1, self.cfg.filter_frames);
                for (c, m) in o.center.iter_mut().zip(mean) {
                    *c = m;
                }
            }
        }
        scratch
    }

    /// Activity flags for a whole trajectory (training and evaluation use the same code
    /// path as the server).
    pub fn for_trajectory<'a>(
        cfg: ActivityConfig,
        frames: impl Iterator<Item = &'a [ObjectBox]>,
    ) -> Vec<Vec<bool>> {
        let mut ep = Self::new(cfg);
        frames
            .map(|objects| {
                let mut out = Vec::with_capacity(objects.len());
                ep.observe(objects, &mut out);
                out
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(x: f32) -> Vec<ObjectBox> {
        // diag = 2·‖(0.5, 0.5)‖ ≈ 1.414
        vec![ObjectBox {
            id: "b".into(),
            class: "block".into(),
            robot: false,
            center: vec![x, 0.0],
            half_extents: vec![0.5, 0.5],
            orientation: vec![],
        }]
    }

    fn run(cfg: ActivityConfig, xs: &[f32]) -> Vec<bool> {
        let frames: Vec<_> = xs.iter().map(|x| block(*x)).collect();
        EpisodeActivity::for_trajectory(cfg, frames.iter().map(|f| f.as_slice()))
            .into_iter()
            .map(|v| v[0])
            .collect()
    }

    fn cfg(window: usize, threshold: f32, smoothing: usize) -> ActivityConfig {
        ActivityConfig {
            window,
            threshold,
            smoothing,
            alpha: 2.0,
            average: 1,
            filter_frames: 0,
        }
    }

    #[test]
    fn averaging_ignores_jitter_and_keeps_real_motion() {
        // ±0.4 jitter around 0 (0.28 of the 1.414 diagonal per frame, 0.57 peak to peak):
        // the paper's criterion fires, means of 4 frames do not.
        let jitter: Vec<f32> = (0..30)
            .map(|t| if t % 2 == 0 { 0.4 } else { -0.4 })
            .collect();
        let raw = ActivityConfig {
            threshold: 0.3,
            ..cfg(5, 0.3, 3)
        };
        assert!(run(raw, &jitter).iter().any(|a| *a));
        let averaged = ActivityConfig { average: 4, ..raw };
        assert!(run(averaged, &jitter).iter().all(|a| !a));
        // The same jitter on top of a steady 0.2 per frame: over k = 5 frames the means
        // move 1.0, 0.71 of the diagonal.
        let moving: Vec<f32> = jitter
            .iter()
            .enumerate()
            .map(|(t, j)| 0.2 * t as f32 + j)
            .collect();
        assert!(run(averaged, &moving)[12..].iter().all(|a| *a));
    }

    #[test]
    fn average_of_one_is_the_paper_criterion() {
        let xs: Vec<f32> = (0..12).map(|t| ((t * 7919) % 13) as f32 * 0.05).collect();
        for (k, tau, m) in [(1, 0.02, 1), (3, 0.05, 2), (10, 0.1, 3)] {
            let a = run(cfg(k, tau, m), &xs);
            // A direct transcription of eq. 3 with smoothing and persistence.
            let (mut run_len, mut active, mut expect) = (0, false, vec![]);
            for t in 0..xs.len() {
                let r = t.saturating_sub(k);
                let moved = t > 0 && (xs[t] - xs[r]).abs() / 2f32.sqrt() > tau;
                run_len = if moved { run_len + 1 } else { 0 };
                active |= run_len >= m;
                expect.push(active);
            }
            assert_eq!(a, expect, "k={k} τ={tau} m={m}");
        }
    }

    #[test]
    fn static_object_stays_inactive() {
        assert!(run(cfg(3, 0.01, 1), &[1.0; 10]).iter().all(|a| !a));
    }

    #[test]
    fn threshold_is_relative_to_the_diagonal() {
        // Displacement 0.1 over diag 1.414 = 0.0707.
        assert_eq!(run(cfg(1, 0.07, 1), &[0.0, 0.1]), vec![false, true]);
        assert_eq!(run(cfg(1, 0.071, 1), &[0.0, 0.1]), vec![false, false]);
    }

    #[test]
    fn window_compares_with_k_frames_back() {
        // Moves 0.05 per frame: over k=1 that is 0.035 < τ=0.06, over k=2 it is 0.071 > τ.
        let xs: Vec<f32> = (0..6).map(|t| 0.05 * t as f32).collect();
        assert!(run(cfg(1, 0.06, 1), &xs).iter().all(|a| !a));
        let k2 = run(cfg(2, 0.06, 1), &xs);
        // t=1 compares with the first frame (t<k): 0.035; t=2 compares with t=0: 0.071.
        assert_eq!(k2, vec![false, false, true, true, true, true]);
    }

    #[test]
    fn before_k_frames_compares_with_the_first_frame() {
        // One jump at t=1 then still: with k=10 every later frame still differs from frame 0.
        let xs = [0.0, 1.0, 1.0, 1.0];
        assert_eq!(run(cfg(10, 0.1, 3), &xs), vec![false, false, false, true]);
        // With k=1 only the jump frame moved; smoothing m=3 never triggers.
        assert_eq!(run(cfg(1, 0.1, 3), &xs), vec![false; 4]);
    }

    #[test]
    fn smoothing_needs_m_consecutive_frames() {
        // Jitter: moves, stays, moves, stays — never 2 in a row with k=1.
        let xs = [0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0];
        assert!(run(cfg(1, 0.1, 2), &xs).iter().all(|a| !a));
        let steady = [0.0, 1.0, 2.0, 3.0];
        assert_eq!(run(cfg(1, 0.1, 2), &steady), vec![false, false, true, true]);
    }

    #[test]
    fn active_persists_after_the_object_stops() {
        let xs = [0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0];
        let a = run(cfg(1, 0.1, 2), &xs);
        assert_eq!(a, vec![false, false, true, true, true, true, true, true]);
    }

    #[test]
    fn moving_reports_motion_since_the_previous_frame() {
        let mut ep = EpisodeActivity::new(cfg(40, 0.01, 3));
        let mut out = Vec::new();
        let mut seen = Vec::new();
        for x in [0.0, 0.0, 0.5, 1.0, 1.0, 1.0] {
            ep.observe(&block(x), &mut out);
            seen.push(ep.moving());
        }
        assert_eq!(seen, vec![false, false, true, true, false, false]);
    }

    #[test]
    fn filtered_centres_are_the_means_of_the_last_frames_and_robots_stay_raw() {
        let cfg = ActivityConfig {
            average: 2,
            filter_frames: 3,
            ..cfg(5, 0.3, 3)
        };
        let mut ep = EpisodeActivity::new(cfg);
        let (mut flags, mut scratch) = (Vec::new(), Vec::new());
        let xs = [0.0f32, 0.3, 0.9, 1.2, 2.4];
        for (t, x) in xs.iter().enumerate() {
            let mut frame = block(*x);
            frame.push(ObjectBox {
                id: "arm".into(),
                robot: true,
                ..frame[0].clone()
            });
            ep.observe(&frame, &mut flags);
            let seen = ep.filtered(&frame, &mut scratch);
            let last = &xs[t.saturating_sub(2)..=t];
            let mean = last.iter().sum::<f32>() / last.len() as f32;
            assert!((seen[0].center[0] - mean).abs() < 1e-6, "t={t}: {seen:?}");
            assert_eq!(seen[0].center.len(), 2);
            assert_eq!(
                (&seen[0].id, &seen[0].half_extents),
                (&frame[0].id, &frame[0].half_extents)
            );
            assert_eq!(seen[1], frame[1], "a robot node is read as detected");
        }
        // Off: the frame itself, not a copy.
        let mut off = EpisodeActivity::new(ActivityConfig {
            filter_frames: 1,
            ..cfg
        });
        let frame = block(1.0);
        off.observe(&frame, &mut flags);
        assert!(std::ptr::eq(
            off.filtered(&frame, &mut scratch),
            frame.as_slice()
        ));
    }

    #[test]
    fn robot_objects_are_never_active() {
        let mut ep = EpisodeActivity::new(cfg(1, 0.0001, 1));
        let mut out = Vec::new();
        for x in [0.0, 1.0, 2.0] {
            let mut f = block(x);
            f[0].robot = true;
            ep.observe(&f, &mut out);
            assert_eq!(out, vec![false]);
        }
    }
}
