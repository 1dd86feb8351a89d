//! Request-level errors and their gRPC codes. Per-frame problems are not errors of the
//! request: they travel in `FrameResult.error`.
use std::time::Duration;

use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

use super::registry::RegistryError;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    #[error("unknown task '{task}' (serving: {known})")]
    UnknownTask { task: String, known: String },
    #[error("{message}")]
    Overloaded {
        message: String,
        retry_after: Duration,
    },
    #[error("{0}")]
    Unavailable(String),
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error("scoring failed: {0}")]
    Internal(String),
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let code = match &e {
            ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
            ServiceError::UnknownTask { .. } => Code::NotFound,
            ServiceError::Overloaded { retry_after, .. } => {
                // google.rpc.RetryInfo, the standard way to tell a client when to retry.
                return Status::with_error_details(
                    Code::ResourceExhausted,
                    e.to_string(),
                    ErrorDetails::with_retry_info(Some(*retry_after)),
                );
            }
            ServiceError::Unavailable(_) => Code::Unavailable,
            ServiceError::Registry(r) => match r {
                RegistryError::PathRefused(_) => Code::PermissionDenied,
                RegistryError::NotFound(_) | RegistryError::UnknownModel(_) => Code::NotFound,
                RegistryError::Invalid(_) => Code::InvalidArgument,
                RegistryError::Conflict(_) => Code::AlreadyExists,
                RegistryError::Precondition(_) => Code::FailedPrecondition,
            },
            ServiceError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}
