//! Model registry (versions, activation, rollback, models-root confinement), the bounded
//! episode store, and batched scoring over the bundled models.
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gordon::proto;
use gordon::service::episodes::{EpisodeLimits, EpisodeState, EpisodeStore, Eviction};
use gordon::service::metrics::Metrics;
use gordon::service::registry::RegistryError;
use gordon::service::request::ScoreJob;
use gordon::service::scoring::Limits;
use gordon::service::{ModelRegistry, Scorer};

fn bundled() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// A fresh models root holding stub-place1 version 1 (a copy of the bundled one).
fn root(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gordon-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    copy_version(&dir, "1");
    dir
}

fn copy_version(root: &Path, version: &str) {
    let src = bundled().join("stub-place1/1");
    let dst = root.join("stub-place1").join(version);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    let path = dst.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["version"] = serde_json::Value::String(version.into());
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn paths_outside_the_models_root_are_refused() {
    let dir = root("paths");
    let reg = ModelRegistry::new(&dir);
    reg.load_root();
    let outside = dir.with_extension("outside");
    let _ = std::fs::remove_dir_all(&outside);
    copy_version(&outside, "9");
    #[cfg(unix)]
    std::os::unix::fs::symlink(outside.join("stub-place1/9"), dir.join("link")).unwrap();
    for bad in [
        "../x/stub-place1/9",
        "/etc",
        "stub-place1/../stub-place1/1",
        "./stub-place1/1",
        "stub-place1/./1",
        "",
        "link",
    ] {
        let err = reg.load(bad, false).unwrap_err();
        assert!(matches!(err, RegistryError::PathRefused(_)), "{bad}: {err}");
    }
    assert!(matches!(
        reg.load("stub-place1/2", false).unwrap_err(),
        RegistryError::NotFound(_)
    ));
    assert_eq!(reg.active("stub-place1").unwrap().version, "1");
}

#[test]
fn versions_activate_roll_back_and_unload() {
    let dir = root("versions");
    let reg = ModelRegistry::new(&dir);
    assert!(!reg.is_ready());
    let report = reg.load_root();
    assert!(reg.is_ready());
    assert_eq!(
        report.loaded,
        vec![("stub-place1".to_string(), "1".to_string())]
    );
    let v1 = reg.active("stub-place1").unwrap();

    copy_version(&dir, "2");
    let v2 = reg.load("stub-place1/2", false).unwrap();
    assert_ne!(v1.hash, v2.hash);
    assert!(
        Arc::ptr_eq(&reg.active("stub-place1").unwrap(), &v1),
        "load without activate keeps the active version"
    );
    // Loading the same bundle again is a no-op.
    assert!(Arc::ptr_eq(&reg.load("stub-place1/2", false).unwrap(), &v2));

    reg.activate("stub-place1", "2").unwrap();
    assert!(Arc::ptr_eq(&reg.active("stub-place1").unwrap(), &v2));
    assert!(matches!(
        reg.unload("stub-place1", "2").unwrap_err(),
        RegistryError::Precondition(_)
    ));
    reg.rollback("stub-place1").unwrap();
    assert!(Arc::ptr_eq(&reg.active("stub-place1").unwrap(), &v1));
    assert!(matches!(
        reg.rollback("stub-place1").unwrap_err(),
        RegistryError::Precondition(_)
    ));
    assert!(Arc::ptr_eq(&reg.unload("stub-place1", "2").unwrap(), &v2));
    assert_eq!(reg.snapshot().tasks["stub-place1"].versions.len(), 1);

    // A corrupt bundle is refused and changes nothing.
    copy_version(&dir, "3");
    std::fs::write(dir.join("stub-place1/3/goal.safetensors"), b"not a tensor").unwrap();
    assert!(matches!(
        reg.load("stub-place1/3", true).unwrap_err(),
        RegistryError::Invalid(_)
    ));
    assert!(Arc::ptr_eq(&reg.active("stub-place1").unwrap(), &v1));
}

/// Rewrites the manifest of `<root>/<dir>/<sub>` to claim `version`.
fn claim_version(root: &Path, dir: &str, sub: &str, version: &str) {
    let path = root.join(dir).join(sub).join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["version"] = serde_json::Value::String(version.into());
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn a_bundle_claiming_another_directory_or_a_loaded_version_is_refused() {
    // stub-place1/2 holds a copy of version 1: at start and through LoadModel alike.
    let dir = root("claims");
    copy_version(&dir, "2");
    claim_version(&dir, "stub-place1", "2", "1");
    let reg = ModelRegistry::new(&dir);
    let report = reg.load_root();
    assert_eq!(report.loaded, vec![("stub-place1".into(), "1".into())]);
    assert_eq!(report.refused.len(), 1, "{:?}", report.refused);
    assert!(report.refused[0]
        .1
        .contains("manifest says version '1' but the directory is '2'"));
    let err = reg.load("stub-place1/2", true).unwrap_err();
    assert!(matches!(err, RegistryError::Invalid(_)), "{err}");
    assert_eq!(reg.snapshot().tasks["stub-place1"].versions.len(), 1);
    assert_eq!(reg.active("stub-place1").unwrap().path, "stub-place1/1");

    // Another task's directory holding stub-place1 version 1 (its layout is otherwise
    // right): the second claim of a loaded version is refused, the first keeps serving.
    let dir = root("claims-alias");
    let alias = dir.join("alias/1");
    std::fs::create_dir_all(&alias).unwrap();
    for e in std::fs::read_dir(dir.join("stub-place1/1")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), alias.join(e.file_name())).unwrap();
    }
    let reg = ModelRegistry::new(&dir);
    let report = reg.load_root();
    assert_eq!(report.loaded.len(), 1, "{:?}", report.loaded);
    assert_eq!(report.refused.len(), 1, "{:?}", report.refused);
    assert!(
        report.refused[0].1.contains("already loaded from"),
        "{:?}",
        report.refused
    );
    assert_eq!(reg.snapshot().tasks["stub-place1"].versions.len(), 1);
}

#[test]
fn episode_store_evicts_lru_and_idle_and_remembers_why() {
    let reg = ModelRegistry::new(&bundled());
    reg.load_root();
    let model = reg.active("stub-place1").unwrap();
    let limits = EpisodeLimits {
        max_episodes: 3,
        max_bytes: usize::MAX,
        idle_ttl: Duration::from_secs(10),
    };
    let mut store = EpisodeStore::new(limits);
    let t0 = Instant::now();
    for (k, id) in ["a", "b", "c"].into_iter().enumerate() {
        store.insert(
            "t",
            id,
            EpisodeState::new(model.clone(), 0, t0 + Duration::from_millis(k as u64)),
        );
    }
    let per = store.bytes() / 3;
    assert!(per > 0);
    store.get_mut("t", "a").unwrap().last_seen = t0 + Duration::from_millis(5);
    store.insert(
        "t",
        "d",
        EpisodeState::new(model.clone(), 0, t0 + Duration::from_millis(6)),
    );
    assert_eq!(store.len(), 3);
    assert!(store.get_mut("t", "b").is_none());
    assert_eq!(store.eviction("t", "b"), Some(Eviction::Capacity));
    assert_eq!(store.take_evictions(), [0, 1]);

    // Idle: everything older than the TTL goes.
    store.sweep(t0 + Duration::from_secs(11));
    assert!(store.is_empty());
    assert_eq!(store.bytes(), 0);
    assert_eq!(store.eviction("t", "a"), Some(Eviction::Idle));
    assert_eq!(store.take_evictions(), [3, 0]);

    // A memory budget of two episodes caps the count at two.
    let mut store = EpisodeStore::new(EpisodeLimits {
        max_episodes: 100,
        max_bytes: 2 * per,
        idle_ttl: Duration::from_secs(10),
    });
    for id in ["a", "b", "c", "d"] {
        store.insert("t", id, EpisodeState::new(model.clone(), 0, Instant::now()));
    }
    assert_eq!(store.len(), 2);
    assert!(store.bytes() <= 2 * per);
    // A reset of an evicted id clears its tombstone.
    store.insert("t", "a", EpisodeState::new(model, 0, Instant::now()));
    assert_eq!(store.eviction("t", "a"), None);
}

fn scene_frames(episode: &str, n: usize) -> Vec<proto::Frame> {
    // A block sliding right over a static region; robot gripper following it.
    (0..n)
        .map(|i| {
            let x = 0.1 + 0.01 * i as f32;
            let obj =
                |id: &str, class: &str, robot: bool, c: [f32; 2], h: [f32; 2]| proto::Object {
                    id: id.into(),
                    class: class.into(),
                    robot,
                    center: c.to_vec(),
                    half_extents: h.to_vec(),
                    orientation: vec![],
                };
            proto::Frame {
                episode_id: episode.into(),
                step: i as u64,
                reset: i == 0,
                subtask: None,
                objects: vec![
                    obj("gripper", "gripper", true, [x, 0.3], [0.03, 0.03]),
                    obj("red_block", "red_block", false, [x, 0.2], [0.025, 0.025]),
                    obj("red_region", "red_region", false, [0.7, 0.7], [0.1, 0.1]),
                ],
                end: false,
            }
        })
        .collect()
}

/// A scorer over every bundle in `root`, with the default limits.
fn scorer(root: &Path) -> Scorer {
    let reg = ModelRegistry::new(root);
    reg.load_root();
    Scorer::new(
        Arc::new(reg),
        Limits::default(),
        EpisodeLimits::default(),
        Arc::new(Metrics::default()),
    )
}

#[test]
fn a_batch_of_requests_scores_exactly_like_one_request_at_a_time() {
    let make = || scorer(&bundled());
    let classes = make().describe("stub-place1").unwrap().classes;
    assert!(
        classes.iter().any(|c| c == "red_block") && classes.iter().any(|c| c == "gripper"),
        "{classes:?}"
    );
    let reqs: Vec<proto::ScoreRequest> = (0..6)
        .map(|k| {
            let frames = scene_frames(&format!("e{}", k % 3), 30);
            // Requests 0-2 hold the first 15 frames of e0..e2, 3-5 the rest.
            let part = if k < 3 {
                frames[..15].to_vec()
            } else {
                frames[15..].to_vec()
            };
            proto::ScoreRequest {
                task: "stub-place1".into(),
                sequence: k,
                frames: part,
            }
        })
        .collect();
    let one_by_one: Vec<_> = {
        let s = make();
        reqs.iter()
            .map(|r| s.score(&ScoreJob::from(r.clone())).unwrap())
            .collect()
    };
    let batched: Vec<_> = {
        let s = make();
        let jobs: Vec<ScoreJob> = reqs.iter().cloned().map(ScoreJob::from).collect();
        let refs: Vec<&ScoreJob> = jobs.iter().collect();
        s.score_batch(&refs)
            .into_iter()
            .map(Result::unwrap)
            .collect()
    };
    assert_eq!(one_by_one, batched);
    assert!(one_by_one
        .iter()
        .flat_map(|r| &r.results)
        .all(|r| r.error.is_none()));
    // One bad request in a batch fails alone.
    let s = make();
    let bad = proto::ScoreRequest {
        task: "nope".into(),
        sequence: 9,
        frames: scene_frames("z", 1),
    };
    let [a, bad, b] = [reqs[0].clone(), bad, reqs[3].clone()].map(ScoreJob::from);
    let out = s.score_batch(&[&a, &bad, &b]);
    assert!(out[0].is_ok() && out[1].is_err() && out[2].is_ok());
}

#[test]
fn a_served_episode_with_filtered_centres_scores_like_its_trajectory_offline() {
    // stub-place1 with the centre filter over 4 frames; the block's detections jitter.
    let dir = root("filter");
    let path = dir.join("stub-place1/1/manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["activity"]["filter_frames"] = 4.into();
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let mut frames = scene_frames("f", 30);
    for (i, f) in frames.iter_mut().enumerate() {
        f.objects[1].center[0] += if i % 2 == 0 { 0.02 } else { -0.02 };
    }
    let job = ScoreJob::from(proto::ScoreRequest {
        task: "stub-place1".into(),
        sequence: 0,
        frames,
    });
    let serve = |root: &Path| {
        let resp = scorer(root).score(&job).unwrap();
        assert!(resp.results.iter().all(|r| r.error.is_none()));
        resp.results.iter().map(|r| r.reward).collect::<Vec<f32>>()
    };
    let served = serve(&dir);
    let bundle = gordon_core::Bundle::load(
        &dir.join("stub-place1/1"),
        &gordon_core::device::inference(),
    )
    .unwrap();
    let model = &bundle.model;
    assert!(model.activity.filters());
    // The objects as the server's request edge converted them.
    let refs: Vec<&[gordon_core::ObjectBox]> = job
        .frames()
        .iter()
        .map(|f| job.objects(f.as_ref().unwrap()))
        .collect();
    let mut batch = gordon_core::GraphBatch::new(&model.scene);
    batch.push_trajectory(&model.scene, model.activity, &refs);
    let mut scores = Vec::new();
    model.score_fast(&batch, &mut Default::default(), &mut scores);
    let offline: Vec<f32> = scores.iter().map(|s| s.reward).collect();
    assert_eq!(served, offline, "served and offline differ");
    // The filter is what the graph read: the unfiltered bundle scores these frames otherwise.
    let raw = serve(&bundled());
    assert!(
        served.iter().zip(&raw).skip(1).any(|(a, b)| a != b),
        "the filter changed no reward"
    );
}

#[test]
fn a_served_episode_pays_the_rest_gated_bonus_its_trajectory_gets_offline() {
    // stub-place1 with its classifier always firing and a rest gate of 2 cm per frame; the
    // block and the gripper move 1 cm per frame for 15 frames, then stop.
    let dir = root("rest");
    let path = dir.join("stub-place1/1/manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["reward"]["goal_threshold"] = 0.0.into();
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let ungated = dir.join("ungated");
    std::fs::create_dir_all(&ungated).unwrap();
    std::fs::rename(dir.join("stub-place1"), ungated.join("stub-place1")).unwrap();
    copy_version(&dir, "1");
    std::fs::copy(ungated.join("stub-place1/1/manifest.json"), &path).unwrap();
    m["reward"]["rest"] = serde_json::json!({ "threshold": 0.02 });
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let mut frames = scene_frames("r", 24);
    for f in frames.iter_mut().skip(15) {
        f.objects[0].center[0] = 0.24;
        f.objects[1].center[0] = 0.24;
    }
    let job = ScoreJob::from(proto::ScoreRequest {
        task: "stub-place1".into(),
        sequence: 0,
        frames,
    });
    let serve = |root: &Path| {
        let resp = scorer(root).score(&job).unwrap();
        assert!(resp.results.iter().all(|r| r.error.is_none() && r.goal));
        resp.results.iter().map(|r| r.reward).collect::<Vec<f32>>()
    };
    let (served, plain) = (serve(&dir), serve(&ungated));
    let bundle = gordon_core::Bundle::load(
        &dir.join("stub-place1/1"),
        &gordon_core::device::inference(),
    )
    .unwrap();
    let model = &bundle.model;
    let refs: Vec<&[gordon_core::ObjectBox]> = job
        .frames()
        .iter()
        .map(|f| job.objects(f.as_ref().unwrap()))
        .collect();
    let mut batch = gordon_core::GraphBatch::new(&model.scene);
    batch.push_trajectory(&model.scene, model.activity, &refs);
    let mut scores = Vec::new();
    model.score_fast(&batch, &mut Default::default(), &mut scores);
    let offline: Vec<f32> = scores.iter().map(|s| s.reward).collect();
    assert_eq!(served, offline, "served and offline differ");
    let beta = model.params.beta;
    for (t, (s, p)) in served.iter().zip(&plain).enumerate() {
        // Half the bonus while moving 1 cm per frame, all of it three frames after the stop.
        let share = match t {
            0 => 1.0,
            1..=16 => 0.5,
            _ => 1.0,
        };
        assert!(
            (p - s - beta * (1.0 - share)).abs() < 1e-4,
            "frame {t}: {s} vs {p}"
        );
    }
}
