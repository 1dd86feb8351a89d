//! Hard negatives for the reward-quality report (`gordon eval --negatives DIR`).
//!
//! `DIR` holds one `<kind>.jsonl` per kind of negative (wrong order, misplaced, lift and
//! hold, arm only, …): unsuccessful episodes in the dataset format. For every variant, per
//! kind, on clean and on noisy frames (the report's [`DetectionNoise`]):
//!
//! * `end_win`: over every (fresh success, negative) pair, the fraction in which the
//!   success's final frame has the higher dense reward `−s‖z − z_g‖`; ties count half.
//! * `rho`: [`discrimination`] of the fresh successes' returns over the kind's returns.
//! * `goal_fp`: the fraction of the kind's episodes on which the goal bonus fires
//!   (`goal_prob ≥ τ_c`) on any frame; only for variants with a goal classifier.
//!
//! And on the fresh successes: `goal_recall` (per episode, the fraction of its final
//! [`goal_window`] frames on which the bonus fires, averaged over episodes),
//! `goal_fires_episodes` (the fraction of episodes on which it fires in that window) and
//! Spearman(dense reward, t), mean and minimum over episodes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::dataset::{without_robot_flags, Dataset, DatasetError, Episode, Reader};
use crate::metrics::{discrimination, spearman_with_time};
use crate::noise::DetectionNoise;
use crate::reward::RewardModel;
use crate::scene::SceneSpec;

#[derive(Debug, thiserror::Error)]
pub enum NegativesError {
    #[error("{}: no such directory", .0.display())]
    MissingDir(PathBuf),
    #[error("{}: not a directory (it should hold one <kind>.jsonl file per kind of negative)", .0.display())]
    NotADir(PathBuf),
    #[error("{}: no <kind>.jsonl files", .0.display())]
    NoKinds(PathBuf),
    #[error("{}: empty: a kind of negative needs at least one episode", .0.display())]
    EmptyKind(PathBuf),
    #[error("{}: episode '{episode}' is a success (its last frame says `success: true`); a negatives file holds unsuccessful episodes only", path.display())]
    Success { path: PathBuf, episode: String },
    #[error("{}: no successful episodes to compare the negatives with", .0.display())]
    NoFresh(PathBuf),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

/// One kind of negative: `<name>.jsonl`, every episode unsuccessful.
#[derive(Debug, Clone)]
pub struct NegativeKind {
    pub name: String,
    pub file: PathBuf,
    pub data: Dataset,
}

/// The fresh successes and every kind of negative.
#[derive(Debug, Clone)]
pub struct NegativeSet {
    pub dir: PathBuf,
    /// Where the fresh successes came from (the validation set unless given).
    pub fresh_source: PathBuf,
    pub fresh: Dataset,
    /// Sorted by name.
    pub kinds: Vec<NegativeKind>,
}

impl NegativeSet {
    /// Reads `dir`'s kinds; `fresh` keeps only the successes of `fresh_data` (read from `fresh_source`).
    pub fn read(
        dir: &Path,
        fresh_data: &Dataset,
        fresh_source: &Path,
    ) -> Result<Self, NegativesError> {
        let kinds = read_kinds(dir)?;
        let fresh = successes_of(fresh_data, fresh_source)?;
        Ok(Self {
            dir: dir.into(),
            fresh_source: fresh_source.into(),
            fresh,
            kinds,
        })
    }
}

/// The successes of `data`; refused when there are none.
pub fn successes_of(data: &Dataset, source: &Path) -> Result<Dataset, NegativesError> {
    let episodes: Vec<Episode> = data.successes().cloned().collect();
    if episodes.is_empty() {
        return Err(NegativesError::NoFresh(source.into()));
    }
    Ok(Dataset {
        episodes,
        box_dim: data.box_dim,
    })
}

/// Every `*.jsonl` of `dir` (sorted by name), one kind each, named by its file stem.
pub fn read_kinds(dir: &Path) -> Result<Vec<NegativeKind>, NegativesError> {
    if !dir.exists() {
        return Err(NegativesError::MissingDir(dir.into()));
    }
    if !dir.is_dir() {
        return Err(NegativesError::NotADir(dir.into()));
    }
    let rd = std::fs::read_dir(dir).map_err(|source| DatasetError::Io {
        path: dir.into(),
        source,
    })?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(NegativesError::NoKinds(dir.into()));
    }
    files.iter().map(|f| read_kind(f)).collect()
}

/// One kind file. Being in the negatives directory makes an episode a negative: only an
/// explicit `success: true` on its last frame is refused.
pub fn read_kind(path: &Path) -> Result<NegativeKind, NegativesError> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.into(),
        source,
    })?;
    if text.trim().is_empty() {
        return Err(NegativesError::EmptyKind(path.into()));
    }
    let mut reader = Reader::default();
    reader.read_str(path, &text)?;
    let mut data = reader.finish(path)?;
    for ep in &mut data.episodes {
        if ep.frames.last().and_then(|f| f.success) == Some(true) {
            return Err(NegativesError::Success {
                path: path.into(),
                episode: ep.id.clone(),
            });
        }
        ep.success = false;
    }
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(NegativeKind {
        name,
        file: path.into(),
        data,
    })
}

/// One episode's per-frame scores under one variant.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeScores {
    pub id: String,
    /// Dense reward `−s‖z − z_g‖` (no goal bonus).
    pub dense: Vec<f64>,
    /// Whether the goal bonus fires (`goal_prob ≥ τ_c`); `None` without a goal classifier.
    pub goal: Option<Vec<bool>>,
}

/// Scores of an episode under a [`RewardModel`] (activity as the server computes it).
pub fn model_scores(model: &RewardModel, ep: &Episode) -> EpisodeScores {
    let s = model.params.distance_scale;
    let scores = model.score_episode(ep);
    EpisodeScores {
        id: ep.id.clone(),
        dense: scores.iter().map(|x| x.dense(s) as f64).collect(),
        goal: Some(scores.iter().map(|x| x.goal).collect()),
    }
}

/// Frames of an episode's final goal window: `⌈q·len⌉`, at least 1 (the classifier's
/// positives in training), 0 for an empty episode.
pub fn goal_window(len: usize, fraction: f32) -> usize {
    if len == 0 {
        return 0;
    }
    ((fraction * len as f32).ceil() as usize).clamp(1, len)
}

/// Fraction of (success, negative) pairs in which the success's final dense reward is
/// higher; ties count half. `None` when either side is empty.
pub fn end_win(success_finals: &[f64], negative_finals: &[f64]) -> Option<f64> {
    if success_finals.is_empty() || negative_finals.is_empty() {
        return None;
    }
    let mut wins = 0.0;
    for s in success_finals {
        for n in negative_finals {
            wins += if s > n {
                1.0
            } else if s == n {
                0.5
            } else {
                0.0
            };
        }
    }
    Some(wins / (success_finals.len() * negative_finals.len()) as f64)
}

/// Fraction of episodes on which the goal bonus fires on any frame, with their ids.
/// `None` without a goal classifier or without episodes.
pub fn goal_fp(negatives: &[EpisodeScores]) -> Option<(f64, Vec<String>)> {
    if negatives.is_empty() {
        return None;
    }
    let mut fired = Vec::new();
    for ep in negatives {
        if ep.goal.as_ref()?.iter().any(|g| *g) {
            fired.push(ep.id.clone());
        }
    }
    Some((fired.len() as f64 / negatives.len() as f64, fired))
}

/// `(goal_recall, goal_fires_episodes)` over successes: per episode, the fraction of its
/// final [`goal_window`] frames on which the bonus fires, averaged; and the fraction of
/// episodes on which it fires there at all. `None` without a classifier or episodes.
pub fn goal_recall(successes: &[EpisodeScores], fraction: f32) -> Option<(f64, f64)> {
    if successes.is_empty() {
        return None;
    }
    let (mut recall, mut fires) = (0.0, 0usize);
    for ep in successes {
        let goal = ep.goal.as_ref()?;
        let w = goal_window(goal.len(), fraction);
        let hits = goal[goal.len() - w..].iter().filter(|g| **g).count();
        recall += if w == 0 { 0.0 } else { hits as f64 / w as f64 };
        fires += usize::from(hits > 0);
    }
    let n = successes.len() as f64;
    Some((recall / n, fires as f64 / n))
}

fn mean(x: impl ExactSizeIterator<Item = f64>) -> f64 {
    let n = x.len();
    if n == 0 {
        f64::NAN
    } else {
        x.sum::<f64>() / n as f64
    }
}

fn finals(eps: &[EpisodeScores]) -> Vec<f64> {
    eps.iter().filter_map(|e| e.dense.last().copied()).collect()
}

/// One kind's numbers on one view (clean or noisy).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KindMetrics {
    pub episodes: usize,
    pub end_win: Option<f64>,
    pub rho: Option<f64>,
    /// Mean return of the kind's episodes (ρ's denominator).
    pub mean_return: f64,
    pub goal_fp: Option<f64>,
    /// The episodes on which the goal bonus fired (`null` without a classifier).
    pub goal_fp_episodes: Option<Vec<String>>,
}

/// The fresh successes' numbers on one view.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FreshMetrics {
    pub episodes: usize,
    /// Mean return (ρ's numerator).
    pub mean_return: f64,
    pub spearman_mean: f64,
    pub spearman_min: f64,
    pub goal_recall: Option<f64>,
    pub goal_fires_episodes: Option<f64>,
}

pub fn kind_metrics(fresh: &[EpisodeScores], negatives: &[EpisodeScores]) -> KindMetrics {
    let dense = |eps: &[EpisodeScores]| eps.iter().map(|e| e.dense.clone()).collect::<Vec<_>>();
    let fp = goal_fp(negatives);
    KindMetrics {
        episodes: negatives.len(),
        end_win: end_win(&finals(fresh), &finals(negatives)),
        rho: discrimination(&dense(fresh), &dense(negatives)),
        mean_return: mean(negatives.iter().map(|e| e.dense.iter().sum::<f64>())),
        goal_fp: fp.as_ref().map(|(f, _)| *f),
        goal_fp_episodes: fp.map(|(_, ids)| ids),
    }
}

pub fn fresh_metrics(fresh: &[EpisodeScores], goal_fraction: f32) -> FreshMetrics {
    let sp: Vec<f64> = fresh.iter().map(|e| spearman_with_time(&e.dense)).collect();
    let recall = goal_recall(fresh, goal_fraction);
    FreshMetrics {
        episodes: fresh.len(),
        mean_return: mean(fresh.iter().map(|e| e.dense.iter().sum::<f64>())),
        spearman_mean: mean(sp.iter().copied()),
        spearman_min: sp.iter().copied().reduce(f64::min).unwrap_or(f64::NAN),
        goal_recall: recall.map(|r| r.0),
        goal_fires_episodes: recall.map(|r| r.1),
    }
}

/// A number on clean frames and under detection noise.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CleanNoisy<T> {
    pub clean: T,
    pub noisy: T,
}

/// Every negatives number of one variant.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VariantNegatives {
    pub fresh: CleanNoisy<FreshMetrics>,
    pub kinds: BTreeMap<String, CleanNoisy<KindMetrics>>,
}

/// What was read: where from, how much.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SetInfo {
    pub source: PathBuf,
    pub episodes: usize,
    pub frames: usize,
}

impl SetInfo {
    fn of(source: &Path, data: &Dataset) -> Self {
        Self {
            source: source.into(),
            episodes: data.episodes.len(),
            frames: data.episodes.iter().map(|e| e.len()).sum(),
        }
    }
}

/// The report's `negatives` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NegativesReport {
    pub dir: PathBuf,
    pub fresh: SetInfo,
    /// The most a reward that reads only the non-robot boxes can reach on the fresh
    /// successes (clean).
    pub masked_bound: MaskedBound,
    pub kinds: BTreeMap<String, SetInfo>,
    pub variants: BTreeMap<String, VariantNegatives>,
}

impl NegativesReport {
    pub fn new(set: &NegativeSet) -> Self {
        Self {
            dir: set.dir.clone(),
            fresh: SetInfo::of(&set.fresh_source, &set.fresh),
            masked_bound: MaskedBound::of(&set.fresh),
            kinds: set
                .kinds
                .iter()
                .map(|k| (k.name.clone(), SetInfo::of(&k.file, &k.data)))
                .collect(),
            variants: BTreeMap::new(),
        }
    }
}

/// Until an object moves, every frame of an episode has the same non-robot boxes, so a
/// reward that reads only those (robot masked) is constant there, and its Spearman with
/// time can be no higher than that of a reward tied over the still prefix and strictly
/// rising after it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MaskedBound {
    /// Mean and least of that Spearman over the episodes.
    pub spearman_mean: f64,
    pub spearman_min: f64,
    /// Mean fraction of an episode's frames before any non-robot box changes.
    pub still_fraction: f64,
}

/// Boxes closer than this (m) to frame 0's count as unchanged (the simulator's settling).
const STILL_TOLERANCE: f32 = 1e-4;

/// Frames at the start of `ep` whose non-robot boxes are frame 0's.
pub fn still_prefix(ep: &Episode) -> usize {
    let boxes = |t: usize| ep.frames[t].objects.iter().filter(|o| !o.robot);
    let same = |t: usize| {
        boxes(t).count() == boxes(0).count()
            && boxes(t).all(|o| {
                boxes(0).any(|a| {
                    a.id == o.id
                        && [
                            (&a.center, &o.center),
                            (&a.half_extents, &o.half_extents),
                            (&a.orientation, &o.orientation),
                        ]
                        .iter()
                        .all(|(x, y)| {
                            x.len() == y.len()
                                && x.iter()
                                    .zip(y.iter())
                                    .all(|(p, q)| (p - q).abs() <= STILL_TOLERANCE)
                        })
                })
            })
    };
    (0..ep.len()).take_while(|&t| same(t)).count()
}

impl MaskedBound {
    pub fn of(data: &Dataset) -> Self {
        let per: Vec<(f64, f64)> = data
            .episodes
            .iter()
            .filter(|e| !e.is_empty())
            .map(|ep| {
                let still = still_prefix(ep);
                let best: Vec<f64> = (0..ep.len())
                    .map(|t| t.saturating_sub(still - 1) as f64)
                    .collect();
                (spearman_with_time(&best), still as f64 / ep.len() as f64)
            })
            .collect();
        Self {
            spearman_mean: mean(per.iter().map(|p| p.0)),
            spearman_min: per.iter().map(|p| p.0).reduce(f64::min).unwrap_or(f64::NAN),
            still_fraction: mean(per.iter().map(|p| p.1)),
        }
    }
}

/// A dataset, clean and with detection noise.
#[derive(Debug, Clone)]
pub(crate) struct Views {
    clean: Dataset,
    noisy: Dataset,
}

impl Views {
    fn new(data: &Dataset, noise: &DetectionNoise) -> Self {
        Self {
            clean: data.clone(),
            noisy: noise.apply(data),
        }
    }

    fn cleared(&self) -> Self {
        Self {
            clean: without_robot_flags(&self.clean),
            noisy: without_robot_flags(&self.noisy),
        }
    }
}

/// The fresh successes and every kind, clean and noisy, ready for scoring.
#[derive(Debug, Clone)]
pub(crate) struct Prepared {
    fresh: Views,
    kinds: Vec<(String, Views)>,
}

impl Prepared {
    pub(crate) fn new(set: &NegativeSet, noise: &DetectionNoise) -> Self {
        Self {
            fresh: Views::new(&set.fresh, noise),
            kinds: set
                .kinds
                .iter()
                .map(|k| (k.name.clone(), Views::new(&k.data, noise)))
                .collect(),
        }
    }

    /// A copy with every robot flag cleared (the robot-included ablation's input).
    pub(crate) fn cleared(&self) -> Self {
        Self {
            fresh: self.fresh.cleared(),
            kinds: self
                .kinds
                .iter()
                .map(|(n, v)| (n.clone(), v.cleared()))
                .collect(),
        }
    }

    /// Every frame valid for a model's scene (vocabulary, dimension, object count).
    pub(crate) fn check(&self, spec: &SceneSpec) -> Result<(), String> {
        let all = std::iter::once(&self.fresh).chain(self.kinds.iter().map(|(_, v)| v));
        for (what, data) in all.flat_map(|v| [("", &v.clean), ("noisy ", &v.noisy)]) {
            for ep in &data.episodes {
                for f in &ep.frames {
                    spec.check(&f.objects).map_err(|e| {
                        format!(
                            "{}: {what}episode '{}' step {}: {e}",
                            ep.source.display(),
                            ep.id,
                            f.step
                        )
                    })?;
                }
            }
        }
        Ok(())
    }
}

/// Every negatives number of one variant, `score` giving an episode's per-frame scores.
pub(crate) fn evaluate_variant(
    set: &Prepared,
    goal_fraction: f32,
    score: impl Fn(&Episode) -> EpisodeScores,
) -> VariantNegatives {
    let all = |d: &Dataset| d.episodes.iter().map(&score).collect::<Vec<_>>();
    let (fresh_clean, fresh_noisy) = (all(&set.fresh.clean), all(&set.fresh.noisy));
    let kinds = set
        .kinds
        .iter()
        .map(|(name, v)| {
            let m = CleanNoisy {
                clean: kind_metrics(&fresh_clean, &all(&v.clean)),
                noisy: kind_metrics(&fresh_noisy, &all(&v.noisy)),
            };
            (name.clone(), m)
        })
        .collect();
    let fresh = CleanNoisy {
        clean: fresh_metrics(&fresh_clean, goal_fraction),
        noisy: fresh_metrics(&fresh_noisy, goal_fraction),
    };
    VariantNegatives { fresh, kinds }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetFrame, ObjectBox};
    use crate::eval::{dense_reward, evaluate, EvalInput, Variant};
    use crate::{Bundle, TrainConfig};

    fn scores(id: &str, dense: &[f64], goal: Option<&[bool]>) -> EpisodeScores {
        EpisodeScores {
            id: id.into(),
            dense: dense.to_vec(),
            goal: goal.map(|g| g.to_vec()),
        }
    }

    #[test]
    fn end_win_orders_pairs_and_counts_ties_half() {
        assert_eq!(end_win(&[-1.0, -0.5], &[-2.0, -3.0]), Some(1.0));
        assert_eq!(end_win(&[-2.0, -3.0], &[-1.0, -0.5]), Some(0.0));
        assert_eq!(end_win(&[-1.0], &[-1.0]), Some(0.5));
        // (1,2) lose, (1,3) lose, (3,2) win, (3,3) tie: 1.5 / 4.
        assert_eq!(end_win(&[1.0, 3.0], &[2.0, 3.0]), Some(0.375));
        assert_eq!(end_win(&[], &[1.0]), None);
        assert_eq!(end_win(&[1.0], &[]), None);
        // Only the final frame counts: a negative that ends lower loses whatever came before.
        let fresh = [scores("s", &[-9.0, -1.0], None)];
        let neg = [
            scores("n", &[0.0, -2.0], None),
            scores("m", &[-5.0, -1.0], None),
        ];
        assert_eq!(kind_metrics(&fresh, &neg).end_win, Some(0.75));
    }

    #[test]
    fn goal_fp_counts_episodes_on_which_the_bonus_ever_fires() {
        let f = false;
        let neg = [
            scores("a", &[0.0; 3], Some(&[f, f, true])),
            scores("b", &[0.0; 3], Some(&[f, f, f])),
            scores("c", &[0.0; 3], Some(&[true, f, f])),
        ];
        let (fp, ids) = goal_fp(&neg).unwrap();
        assert!((fp - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(ids, vec!["a".to_string(), "c".to_string()]);
        assert_eq!(
            goal_fp(&[scores("a", &[0.0], None)]),
            None,
            "no classifier: no goal_fp"
        );
        assert_eq!(goal_fp(&[]), None);
        let m = kind_metrics(&[scores("s", &[-1.0; 3], None)], &neg);
        assert_eq!(
            m.goal_fp_episodes.as_deref(),
            Some(&["a".to_string(), "c".to_string()][..])
        );
        assert_eq!((m.mean_return, m.episodes), (0.0, 3));
    }

    #[test]
    fn goal_recall_reads_the_final_goal_window() {
        assert_eq!(goal_window(10, 0.03), 1);
        assert_eq!(goal_window(100, 0.03), 3);
        assert_eq!(goal_window(101, 0.03), 4);
        assert_eq!(goal_window(1, 0.5), 1);
        assert_eq!(goal_window(0, 0.03), 0);
        let mut a = vec![true; 100]; // fires early too, but only the last 3 frames count
        a[98] = false;
        let mut b = vec![false; 10];
        b[3] = true; // fires, but not in its final frame
        let fresh = [
            scores("a", &[0.0; 100], Some(&a)),
            scores("b", &[0.0; 10], Some(&b)),
        ];
        let (recall, fires) = goal_recall(&fresh, 0.03).unwrap();
        assert!((recall - (2.0 / 3.0) / 2.0).abs() < 1e-12, "{recall}");
        assert_eq!(fires, 0.5);
        assert_eq!(goal_recall(&[scores("a", &[0.0], None)], 0.03), None);
        let m = fresh_metrics(
            &[
                scores("up", &[-3.0, -2.0, -1.0], None),
                scores("down", &[-1.0, -2.0, -3.0], None),
            ],
            0.03,
        );
        assert_eq!(
            (m.spearman_mean, m.spearman_min, m.mean_return),
            (0.0, -1.0, -6.0)
        );
        assert_eq!((m.goal_recall, m.goal_fires_episodes), (None, None));
    }

    #[test]
    fn the_masked_bound_ties_the_frames_before_an_object_moves() {
        // The arm moves from the first frame; the block only from frame 3.
        let line = |t: usize, x: f32, arm: f32| {
            format!(
                r#"{{"episode":"E","step":{t},"objects":[{{"id":"a","class":"block","center":[{x},0.2],"half_extents":[0.03,0.03]}},{{"id":"arm","class":"arm","robot":true,"center":[{arm},0.5],"half_extents":[0.05,0.05]}}]}}"#
            )
        };
        let xs = [0.1, 0.1, 0.10005, 0.2, 0.3, 0.4];
        let text: Vec<String> = xs
            .iter()
            .enumerate()
            .map(|(t, &x)| line(t, x, t as f32 * 0.1))
            .collect();
        let mut reader = Reader::default();
        reader
            .read_str(Path::new("b.jsonl"), &text.join("\n"))
            .unwrap();
        let data = reader.finish(Path::new("b.jsonl")).unwrap();
        assert_eq!(
            still_prefix(&data.episodes[0]),
            3,
            "5e-5 m is settling, not motion"
        );
        let b = MaskedBound::of(&data);
        let expect = spearman_with_time(&[0.0, 0.0, 0.0, 1.0, 2.0, 3.0]);
        assert_eq!((b.spearman_mean, b.spearman_min), (expect, expect));
        assert!(expect < 0.95 && (b.still_fraction - 0.5).abs() < 1e-12);
    }

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("gordon-negatives-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    const LINE: &str = r#"{"episode":"E","step":0,"objects":[{"id":"a","class":"red_block","center":[0.1,0.2],"half_extents":[0.03,0.03]}]}"#;

    #[test]
    fn bad_negatives_directories_are_refused_naming_the_file() {
        let d = tmp("bad");
        let e = read_kinds(&d.join("nope")).unwrap_err().to_string();
        assert!(e.ends_with("nope: no such directory"), "{e}");
        assert!(read_kinds(&d)
            .unwrap_err()
            .to_string()
            .ends_with("no <kind>.jsonl files"));
        std::fs::write(d.join("arm_only.jsonl"), LINE.replace('E', "x") + "\n").unwrap();
        std::fs::write(d.join("misplaced.jsonl"), "\n").unwrap();
        let e = read_kinds(&d).unwrap_err().to_string();
        assert!(e.contains("misplaced.jsonl: empty"), "{e}");
        assert!(read_kinds(&d.join("arm_only.jsonl"))
            .unwrap_err()
            .to_string()
            .contains("not a directory"));
        let won = format!(
            "{}\n{}",
            LINE,
            LINE.replace("\"step\":0", "\"step\":1")
                .replace("]}]}", "]}],\"success\":true}")
        );
        std::fs::write(d.join("misplaced.jsonl"), won).unwrap();
        let e = read_kinds(&d).unwrap_err().to_string();
        assert!(
            e.contains("misplaced.jsonl: episode 'E' is a success"),
            "{e}"
        );
        // Without a success flag, an episode of a negatives file is a negative.
        std::fs::write(d.join("misplaced.jsonl"), LINE.to_string() + "\n").unwrap();
        let kinds = read_kinds(&d).unwrap();
        assert_eq!(
            kinds.iter().map(|k| k.name.as_str()).collect::<Vec<_>>(),
            ["arm_only", "misplaced"]
        );
        assert!(kinds
            .iter()
            .flat_map(|k| &k.data.episodes)
            .all(|e| !e.success));
        let only_failures = kinds[0].data.clone();
        assert!(matches!(
            NegativeSet::read(&d, &only_failures, Path::new("val")),
            Err(NegativesError::NoFresh(_))
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }

    fn obj(id: &str, robot: bool, c: [f32; 2], h: f32) -> ObjectBox {
        // Through serde: optional fields keep their defaults.
        serde_json::from_value(serde_json::json!({"id": id, "class": id, "robot": robot, "center": c, "half_extents": [h, h]})).unwrap()
    }

    /// A stub-place1-like episode: the gripper fetches the red block and carries it into
    /// the red region (`moves`), or the block never moves (arm only).
    fn placement(id: &str, dx: f32, moves: bool) -> Episode {
        let (block0, region, grip0) = ([0.3 + dx, 0.3], [0.5 + dx, 0.78], [0.5, 0.5]);
        let lerp =
            |a: [f32; 2], b: [f32; 2], t: f32| [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
        let frames = (0..48)
            .map(|t| {
                let gripper = if t < 12 {
                    lerp(grip0, block0, t as f32 / 12.0)
                } else {
                    lerp(block0, region, ((t - 12) as f32 / 30.0).min(1.0))
                };
                let block = if moves && t >= 12 { gripper } else { block0 };
                let objects = vec![
                    obj("gripper", true, gripper, 0.04),
                    obj("red_block", false, block, 0.03),
                    obj("blue_block", false, [0.75, 0.35], 0.03),
                    obj("red_region", false, region, 0.08),
                ];
                DatasetFrame {
                    episode: id.into(),
                    step: t,
                    objects,
                    stages: Default::default(),
                    success: Some(moves),
                }
            })
            .collect();
        Episode {
            id: id.into(),
            source: PathBuf::from(format!("{id}.jsonl")),
            frames,
            success: moves,
        }
    }

    fn stub_bundle() -> Bundle {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/stub-place1/1");
        Bundle::load(&dir, &crate::device::inference()).expect("bundled stub-place1 model")
    }

    #[test]
    fn bundled_model_ranks_placements_above_arm_only_and_is_deterministic() {
        let bundle = stub_bundle();
        let model = &bundle.model;
        let fresh = Dataset {
            episodes: (0..3)
                .map(|i| placement(&format!("s{i}"), 0.05 * i as f32, true))
                .collect(),
            box_dim: 2,
        };
        let arm = Dataset {
            episodes: (0..3)
                .map(|i| placement(&format!("a{i}"), 0.05 * i as f32, false))
                .collect(),
            box_dim: 2,
        };
        let set = NegativeSet {
            dir: "neg".into(),
            fresh_source: "val".into(),
            fresh,
            kinds: vec![NegativeKind {
                name: "arm_only".into(),
                file: "arm_only.jsonl".into(),
                data: arm,
            }],
        };
        let prepared = Prepared::new(&set, &DetectionNoise::default());
        prepared.check(&model.scene).unwrap();
        let ep = &set.fresh.episodes[0];
        assert_eq!(model_scores(model, ep).dense, dense_reward(model, ep));
        let run = || {
            evaluate_variant(&prepared, model.params.goal_fraction, |ep| {
                model_scores(model, ep)
            })
        };
        let r = run();
        assert_eq!(r, run(), "same inputs and seed, same numbers");
        let arm_only = &r.kinds["arm_only"];
        assert_eq!(arm_only.clean.end_win, Some(1.0), "{r:?}");
        assert!(arm_only.clean.rho.unwrap() < 1.0, "{r:?}");
        assert_eq!(arm_only.clean.goal_fp, Some(0.0), "{r:?}");
        assert!(r.fresh.clean.spearman_mean > 0.5, "{r:?}");
        assert!(r.fresh.clean.goal_recall.is_some() && arm_only.noisy.end_win.is_some());
        assert_ne!(r.fresh.clean, r.fresh.noisy, "noise changes the boxes");
    }

    #[test]
    fn evaluate_reports_negatives_only_when_asked() {
        let bundle = stub_bundle();
        let val = Dataset {
            episodes: vec![placement("s", 0.0, true), placement("f", 0.1, false)],
            box_dim: 2,
        };
        let kinds = vec![NegativeKind {
            name: "arm_only".into(),
            file: "arm_only.jsonl".into(),
            data: Dataset {
                episodes: vec![placement("a", 0.0, false)],
                box_dim: 2,
            },
        }];
        let set = NegativeSet {
            dir: "neg".into(),
            fresh_source: "val".into(),
            fresh: successes_of(&val, Path::new("val")).unwrap(),
            kinds,
        };
        let cfg = TrainConfig::default();
        let input = |negatives| EvalInput {
            train: &val,
            val: &val,
            model: Some((&bundle.model, serde_json::json!({}))),
            cfg: &cfg,
            noise: DetectionNoise::default(),
            variants: &[Variant::Ours],
            negatives,
            progress: false,
        };
        let plain = serde_json::to_value(evaluate(input(None)).unwrap().report).unwrap();
        assert!(plain.get("negatives").is_none());
        let with = serde_json::to_value(evaluate(input(Some(&set))).unwrap().report).unwrap();
        assert_eq!(
            with["variants"], plain["variants"],
            "the existing numbers are unchanged"
        );
        assert_eq!(with["negatives"]["fresh"]["episodes"], 1);
        let m = &with["negatives"]["variants"]["ours"]["kinds"]["arm_only"];
        assert!(
            m["clean"]["end_win"].is_number() && m["noisy"]["goal_fp"].is_number(),
            "{m}"
        );
        // A negative the model cannot read is refused naming its file.
        let mut bad = set.clone();
        bad.kinds[0].data.episodes[0].frames[3].objects[1].class = "green_block".into();
        let e = evaluate(input(Some(&bad))).err().unwrap().to_string();
        assert!(e.starts_with("ours: a.jsonl: episode 'a' step 3:"), "{e}");
    }
}
