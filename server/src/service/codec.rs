//! The prost codec with undecodable requests answered as INVALID_ARGUMENT (tonic's own
//! codec says INTERNAL, which would blame the server for the client's bytes).
use std::marker::PhantomData;

use prost::Message;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic::Status;
use tonic_prost::ProstCodec;

#[derive(Debug, Clone)]
pub struct StrictProstCodec<T, U>(ProstCodec<T, U>);

impl<T, U> Default for StrictProstCodec<T, U> {
    fn default() -> Self {
        Self(ProstCodec::default())
    }
}

impl<T, U> Codec for StrictProstCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = <ProstCodec<T, U> as Codec>::Encoder;
    type Decoder = StrictDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        self.0.encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        StrictDecoder(self.0.decoder(), PhantomData)
    }
}

pub struct StrictDecoder<U>(<ProstCodec<(), U> as Codec>::Decoder, PhantomData<U>)
where
    U: Message + Default + Send + 'static;

impl<U: Message + Default + Send + 'static> Decoder for StrictDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.0
            .decode(buf)
            .map_err(|s| Status::invalid_argument(format!("malformed request: {}", s.message())))
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}

/// tonic answers a request over the size limit with OUT_OF_RANGE; gRPC's status-code
/// guide (and grpc-core) say RESOURCE_EXHAUSTED. Rewrites that one trailers-only answer.
pub fn size_limit_is_resource_exhausted<B>(mut resp: http::Response<B>) -> http::Response<B> {
    let h = resp.headers();
    let out_of_range = h.get("grpc-status").is_some_and(|v| v == "11");
    if out_of_range
        && h.get("grpc-message")
            .and_then(|v| v.to_str().ok())
            .is_some_and(is_size_limit)
    {
        resp.headers_mut()
            .insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    resp
}

/// Whether a (possibly percent-encoded) status message is tonic's size-limit error.
pub fn is_size_limit(message: &str) -> bool {
    message.contains("message length too large")
        || message.contains("message%20length%20too%20large")
}
