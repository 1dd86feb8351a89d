//! Heap allocations on the scoring path, counted with a counting global allocator: once
//! warm, scoring allocates nothing per frame or object (results share their model's
//! version/hash bytes); what remains is a fixed handful per request (its result vector and
//! the batch's maps), whatever its size.
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use gordon::proto;
use gordon::service::episodes::EpisodeLimits;
use gordon::service::metrics::Metrics;
use gordon::service::request::ScoreJob;
use gordon::service::scoring::Limits;
use gordon::service::{ModelRegistry, Scorer};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn request(episodes: usize, step: u64) -> proto::ScoreRequest {
    let obj = |id: &str, robot: bool, c: [f32; 2], h: f32| proto::Object {
        id: id.into(),
        class: id.into(),
        robot,
        center: c.to_vec(),
        half_extents: vec![h, h],
        orientation: vec![],
    };
    let frames = (0..episodes)
        .map(|e| {
            let x = 0.2 + 0.002 * step as f32 + 0.0001 * e as f32;
            proto::Frame {
                episode_id: format!("e{e}"),
                step,
                reset: step == 0,
                subtask: None,
                objects: vec![
                    obj("gripper", true, [x, 0.4], 0.03),
                    obj("red_block", false, [x, 0.3], 0.025),
                    obj("blue_block", false, [0.6, 0.2], 0.025),
                    obj("red_region", false, [0.8, 0.8], 0.1),
                ],
                end: false,
            }
        })
        .collect();
    proto::ScoreRequest {
        task: "stub-place1".into(),
        sequence: step,
        frames,
    }
}

fn allocations(scorer: &Scorer, req: &proto::ScoreRequest) -> usize {
    // The decoded request is the caller's; converting it at the edge is counted.
    let req = req.clone();
    let before = ALLOCS.load(Ordering::Relaxed);
    let resp = scorer.score(&ScoreJob::from(req)).expect("scored");
    let n = ALLOCS.load(Ordering::Relaxed) - before;
    assert!(resp.results.iter().all(|r| r.error.is_none()));
    drop(resp);
    n
}

#[test]
fn scoring_allocates_nothing_per_frame_once_warm() {
    let registry = ModelRegistry::new(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../models"));
    registry.load_root();
    let scorer = Scorer::new(
        Arc::new(registry),
        Limits::default(),
        EpisodeLimits::default(),
        Arc::new(Metrics::default()),
    );
    // Warm-up: episodes created, buffers grown to the largest batch.
    for step in 0..3 {
        allocations(&scorer, &request(512, step));
    }
    let mut per_batch = Vec::new();
    for (step, n) in [(3, 64usize), (4, 512), (5, 64), (6, 512)] {
        let req = request(n, step);
        per_batch.push((n, allocations(&scorer, &req)));
    }
    eprintln!("allocations per batch (frames, allocations): {per_batch:?}");
    let (small, large) = (per_batch[2].1, per_batch[3].1);
    let per_frame = (large as f64 - small as f64) / (512.0 - 64.0);
    // Amortised growth of the per-batch maps is all that scales with the batch.
    assert!(
        per_frame < 0.1,
        "{per_frame} allocations per frame: {per_batch:?}"
    );
    assert!(small <= 200, "{per_batch:?}");
}
