//! The GORDON reward service: gRPC over the method library (`gordon-core`).
//! It holds frozen models and per-episode state and scores frames; it knows nothing about
//! training.

pub mod proto {
    //! Generated from `proto/gordon/v1/reward.proto`.
    tonic::include_proto!("gordon.v1");
    pub use crate::frame_result::FrameResult;
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("gordon_descriptor");
}

pub mod frame_result;
pub mod service;
