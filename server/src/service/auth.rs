//! The admin service's bearer-token check as a tower layer (as Qdrant's `tonic/auth.rs`):
//! a call without `authorization: Bearer <token>`, or with another token, is answered
//! UNAUTHENTICATED before it reaches the service.
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::server::NamedService;
use tonic::Status;
use tower::{Layer, Service};

/// Checks `authorization: Bearer <token>` in constant time (digests are compared, so the
/// token's length does not leak either).
#[derive(Clone)]
pub struct BearerAuth {
    digest: [u8; 32],
}

impl BearerAuth {
    pub fn new(token: &str) -> Self {
        Self {
            digest: Sha256::digest(token.as_bytes()).into(),
        }
    }

    pub fn check(&self, headers: &http::HeaderMap) -> Result<(), Status> {
        let Some(value) = headers.get("authorization") else {
            return Err(Status::unauthenticated(
                "admin: missing 'authorization: Bearer <token>' metadata",
            ));
        };
        let given = value.as_bytes().strip_prefix(b"Bearer ").unwrap_or(b"");
        let digest: [u8; 32] = Sha256::digest(given).into();
        if bool::from(digest.ct_eq(&self.digest)) && !given.is_empty() {
            Ok(())
        } else {
            Err(Status::unauthenticated("admin: invalid bearer token"))
        }
    }
}

impl<S> Layer<S> for BearerAuth {
    type Service = Authenticated<S>;

    fn layer(&self, inner: S) -> Authenticated<S> {
        Authenticated {
            inner,
            auth: self.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Authenticated<S> {
    inner: S,
    auth: BearerAuth,
}

impl<S: NamedService> NamedService for Authenticated<S> {
    const NAME: &'static str = S::NAME;
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, RB> Service<http::Request<B>> for Authenticated<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<Result<S::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        match self.auth.check(req.headers()) {
            Ok(()) => Box::pin(self.inner.call(req)),
            Err(status) => Box::pin(std::future::ready(Ok(status.into_http()))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(value: Option<&'static str>) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        if let Some(v) = value {
            h.insert("authorization", http::HeaderValue::from_static(v));
        }
        h
    }

    #[test]
    fn only_the_token_passes() {
        let auth = BearerAuth::new("s3cret");
        assert!(auth.check(&headers(Some("Bearer s3cret"))).is_ok());
        let missing = auth.check(&headers(None)).unwrap_err();
        assert_eq!(missing.code(), tonic::Code::Unauthenticated);
        assert!(missing.message().contains("missing"));
        for bad in ["Bearer ", "Bearer s3cretx", "s3cret", "Basic s3cret"] {
            let e = auth.check(&headers(Some(bad))).unwrap_err();
            assert!(e.message().contains("invalid"), "{bad}: {e:?}");
        }
    }

    #[test]
    fn an_empty_configured_token_lets_nobody_in() {
        let auth = BearerAuth::new("");
        assert!(auth.check(&headers(Some("Bearer "))).is_err());
    }
}
