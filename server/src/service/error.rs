//! Request-level errors and their gRPC codes. Per-frame problems are not errors of the
//! request: they travel in `FrameResult.error`.
use tonic::{Code, Status};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    #[error("unknown task '{task}' (serving: {known})")]
    UnknownTask { task: String, known: String },
    #[error("{0}")]
    Overloaded(String),
    #[error("scoring failed: {0}")]
    Internal(String),
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let code = match &e {
            ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
            ServiceError::UnknownTask { .. } => Code::NotFound,
            ServiceError::Overloaded(_) => Code::ResourceExhausted,
            ServiceError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}
