//! Service internals: model registry, per-episode state, batching, frame scoring, the
//! gRPC handlers (reward and admin), metrics and the server lifecycle.
pub mod admin;
pub mod admission;
pub mod auth;
pub mod batcher;
pub mod codec;
pub mod episodes;
pub mod error;
pub mod forward;
pub mod grpc;
pub mod metrics;
pub mod registry;
pub mod request;
pub mod scoring;
pub mod server;
pub mod telemetry;

pub use error::ServiceError;
pub use registry::{LoadedModel, ModelRegistry};
pub use scoring::Scorer;
pub use server::{run, ServeConfig};
