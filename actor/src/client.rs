//! Connecting to the learner, and retrying when it is not there.

use std::time::Duration;

use rand::Rng;
use tonic::Request;
use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use boxpush_proto::MAX_MESSAGE_BYTES;
use boxpush_proto::pb::learner_client::LearnerClient;
use boxpush_proto::pb::policy_client::PolicyClient;

use crate::ActorError;

/// How to reach a boxpush server.
#[derive(Clone, Debug, Default)]
pub struct Connect {
    /// `http://host:port` or `https://host:port`.
    pub url: String,
    /// Bearer token (`authorization: Bearer …`).
    pub token: Option<String>,
    /// PEM CA certificate for TLS.
    pub tls_ca: Option<Vec<u8>>,
    /// Where `tls_ca` came from (named in error messages).
    pub tls_ca_path: Option<String>,
    /// PEM client certificate and key (mutual TLS).
    pub tls_identity: Option<(Vec<u8>, Vec<u8>)>,
}

/// Adds the bearer token to every request.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A learner client with the token interceptor.
pub type Learner = LearnerClient<InterceptedService<Channel, Bearer>>;
/// A policy client with the token interceptor.
pub type Policy = PolicyClient<InterceptedService<Channel, Bearer>>;

impl Connect {
    async fn channel(&self) -> Result<(Channel, Bearer), ActorError> {
        let mut ep = Endpoint::from_shared(self.url.clone())
            .map_err(|e| ActorError::BadUrl {
                url: self.url.clone(),
                reason: e.to_string(),
            })?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true)
            // The learner's windows (the server's transport): a weights message is larger
            // than HTTP/2's default 64 kB.
            .initial_stream_window_size(4 << 20)
            .initial_connection_window_size(8 << 20)
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(20));
        if self.tls_ca.is_some() || self.tls_identity.is_some() {
            if self.url.starts_with("http://") {
                return Err(ActorError::TlsOverPlainHttp {
                    url: self.url.clone(),
                });
            }
            let mut tls = ClientTlsConfig::new();
            if let Some(ca) = &self.tls_ca {
                tls = tls.ca_certificate(Certificate::from_pem(ca));
            }
            if let Some((cert, key)) = &self.tls_identity {
                tls = tls.identity(Identity::from_pem(cert, key));
            }
            ep = ep.tls_config(tls).map_err(|e| ActorError::TlsSettings {
                reason: crate::error_chain(&e),
            })?;
        } else if self.url.starts_with("https://") {
            return Err(ActorError::HttpsWithoutCa {
                url: self.url.clone(),
            });
        }
        let bearer = match &self.token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| ActorError::BadToken)?,
            ),
            None => None,
        };
        let channel = ep.connect().await.map_err(|e| {
            let chain = crate::error_chain(&e);
            if crate::is_certificate_problem(&chain) {
                ActorError::Certificate {
                    advice: crate::certificate_advice(&chain, self.tls_ca_path.as_deref()),
                }
            } else {
                ActorError::from(e)
            }
        })?;
        Ok((channel, Bearer(bearer)))
    }

    /// A plain channel (TLS as configured, no token): for the standard services, such as
    /// `grpc.health.v1`, that need no credentials.
    pub async fn plain_channel(&self) -> Result<Channel, ActorError> {
        Ok(self.channel().await?.0)
    }

    /// Connects a `Learner` client.
    pub async fn learner(&self) -> Result<Learner, ActorError> {
        let (ch, b) = self.channel().await?;
        Ok(LearnerClient::with_interceptor(ch, b)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES))
    }

    /// Connects a `Policy` client.
    pub async fn policy(&self) -> Result<Policy, ActorError> {
        let (ch, b) = self.channel().await?;
        Ok(PolicyClient::with_interceptor(ch, b)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES))
    }
}

/// Capped exponential backoff with full jitter (AWS architecture blog's "full jitter").
#[derive(Clone, Debug)]
pub struct Backoff {
    base: Duration,
    cap: Duration,
    attempt: u32,
}

impl Backoff {
    /// Starts at `base`, never waits more than `cap`.
    pub fn new(base: Duration, cap: Duration) -> Self {
        Self {
            base,
            cap,
            attempt: 0,
        }
    }

    /// The next wait: uniform in [0, min(cap, base·2^attempt)].
    pub fn next_delay(&mut self) -> Duration {
        let exp = self.base.saturating_mul(1u32 << self.attempt.min(16));
        self.attempt = self.attempt.saturating_add(1);
        let ceiling = exp.min(self.cap);
        let f: f64 = rand::rng().random_range(0.0..=1.0);
        ceiling.mul_f64(f).max(Duration::from_millis(10))
    }

    /// After a success.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_is_capped_and_grows() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_secs(2));
        let mut max_seen = Duration::ZERO;
        for _ in 0..50 {
            let d = b.next_delay();
            assert!(d <= Duration::from_secs(2));
            max_seen = max_seen.max(d);
        }
        assert!(max_seen > Duration::from_millis(400));
        b.reset();
        assert!(b.next_delay() <= Duration::from_millis(100));
    }
}
