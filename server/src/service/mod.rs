//! Service internals: model registry, per-episode state, frame scoring, the gRPC
//! handlers and the server lifecycle.
pub mod codec;
pub mod convert;
pub mod episodes;
pub mod error;
pub mod grpc;
pub mod registry;
pub mod scoring;
pub mod server;

pub use error::ServiceError;
pub use registry::{LoadedModel, ModelRegistry};
pub use scoring::Scorer;
pub use server::{run, ServeConfig};
