//! GORDON method library.
//!
//! Scene graphs of detected objects, activity-weighted pooling with robot masking, the
//! GraphTransformer encoder, TCC + reconstruction training, the learned reward and the
//! versioned model bundle; the evaluation harness (detection noise, the GraphIRL baseline, ρ). Nothing here knows about gRPC; the service crate builds on it.

pub mod activity;
pub mod approach;
pub mod augment;
pub mod baseline;
pub mod bundle;
pub mod config;
pub mod dataset;
pub mod device;
pub mod discovery;
pub mod eval;
pub mod fast;
pub mod geometry;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod noise;
pub mod object;
pub mod placement;
pub mod progression;
pub mod rest;
pub mod reward;
pub mod scene;
pub mod train;

pub use activity::{ActivityConfig, EpisodeActivity};
pub use bundle::{Bundle, BundleError, Manifest};
pub use config::TrainConfig;
pub use dataset::{Dataset, DatasetError, DatasetFrame, Episode, ObjectBox};
pub use reward::{FrameScore, RewardModel};
pub use scene::{FieldError, GraphBatch, SceneSpec};
