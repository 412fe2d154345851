//! Transport, security and the standard services: bearer-token auth, TLS (optionally mutual),
//! TCP_NODELAY on every accepted connection, `grpc.health.v1` and server reflection (v1 and
//! v1alpha, so both current tools and grpcurl 1.8 / Python's grpcio-reflection can list the
//! services).

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use boxpush_proto::MAX_MESSAGE_BYTES;
use boxpush_proto::pb;
use subtle::ConstantTimeEq;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Certificate, Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};

use crate::error::{Result, ServerError};
use crate::learner_service::LearnerSvc;
use crate::policy_service::PolicySvc;

/// HTTP/2 flow-control window per stream (bytes a peer may send before it is read).
pub const STREAM_WINDOW: u32 = 4 << 20;
/// HTTP/2 flow-control window per connection.
pub const CONNECTION_WINDOW: u32 = 8 << 20;

/// Network and security settings of a server.
#[derive(Clone, Debug, Default)]
pub struct ServeOptions {
    /// Address to bind (port 0 picks a free port; the bound address is printed).
    pub listen: Option<SocketAddr>,
    /// Bearer token required on every Learner/Policy RPC (health stays open for probes).
    pub token: Option<String>,
    /// PEM certificate chain and key for TLS.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// PEM CA whose certificates clients must present (mutual TLS; needs `tls`).
    pub tls_client_ca: Option<Vec<u8>>,
    /// HTTP/2 and connection limits.
    pub limits: TransportLimits,
}

/// What one client can make the server hold at the transport level. Every field is a flag of
/// `boxpush learner` and `boxpush serve`.
#[derive(Clone, Debug)]
pub struct TransportLimits {
    /// Concurrent HTTP/2 streams per connection (h2 allows any number when unset).
    pub max_streams_per_connection: u32,
    /// Open connections at most; the ones past the cap are closed at once.
    pub max_connections: usize,
    /// HTTP/2 keepalive: a ping after this much silence...
    pub keepalive_interval: Duration,
    /// ...that must be answered within this, or the connection is closed.
    pub keepalive_timeout: Duration,
    /// A TLS handshake that takes longer is abandoned.
    pub tls_handshake_timeout: Duration,
    /// A unary call (Register, Act, GetPolicyInfo) that takes longer is answered
    /// DEADLINE_EXCEEDED.
    pub unary_timeout: Duration,
    /// Bytes of messages still arriving, per connection and in total.
    pub inflight: crate::inflight::InFlightLimits,
}

impl Default for TransportLimits {
    fn default() -> Self {
        Self {
            max_streams_per_connection: 64,
            max_connections: 512,
            keepalive_interval: Duration::from_secs(30),
            keepalive_timeout: Duration::from_secs(10),
            tls_handshake_timeout: Duration::from_secs(10),
            unary_timeout: Duration::from_secs(30),
            inflight: Default::default(),
        }
    }
}

/// Checks `authorization: Bearer TOKEN` when a token is configured. The comparison is
/// constant-time, so response timing does not leak how much of a guess was right.
///
/// Under mutual TLS it also requires a verified client certificate. The TLS layer makes the
/// certificate optional (it still verifies any certificate sent against the client CA), so
/// that health probes, which hold no client certificate, can ask; every Learner and Policy
/// RPC is refused here without one.
#[derive(Clone)]
pub struct Auth {
    token: Option<Arc<String>>,
    client_cert: bool,
}

impl Auth {
    /// An interceptor for `token` (none: every request passes), requiring a client
    /// certificate when `client_cert`.
    pub fn new(token: Option<String>, client_cert: bool) -> Self {
        Self {
            token: token.map(Arc::new),
            client_cert,
        }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> std::result::Result<Request<()>, Status> {
        if self.client_cert && req.peer_certs().is_none_or(|c| c.is_empty()) {
            return Err(Status::unauthenticated(
                "this server requires a client certificate (mutual TLS), and this client sent none",
            ));
        }
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        match got.and_then(|v| v.strip_prefix("Bearer ")) {
            Some(t) if bool::from(t.as_bytes().ct_eq(token.as_bytes())) => Ok(req),
            Some(_) => Err(Status::unauthenticated("bad bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

/// Binds `opts.listen` and serves Policy (and Learner, if given), health and reflection until
/// `stop` is cancelled. Prints `listening on ADDR` once bound (tests and the local cluster
/// read it).
pub async fn serve(
    opts: &ServeOptions,
    learner: Option<LearnerSvc>,
    policy: PolicySvc,
    stop: CancellationToken,
) -> Result<()> {
    let addr = opts
        .listen
        .unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 50051)));
    let listen_err = |source| ServerError::Listen {
        addr: addr.to_string(),
        source,
    };
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(listen_err)?;
    let bound = listener.local_addr().map_err(listen_err)?;
    let auth = Auth::new(opts.token.clone(), opts.tls_client_ca.is_some());
    let (health, health_svc) = tonic_health::server::health_reporter();
    health
        .set_serving::<pb::policy_server::PolicyServer<PolicySvc>>()
        .await;
    if learner.is_some() {
        health
            .set_serving::<pb::learner_server::LearnerServer<LearnerSvc>>()
            .await;
    }
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(boxpush_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_err = |e: tonic_reflection::server::Error| ServerError::Reflection {
        reason: e.to_string(),
    };
    let reflection_v1 = reflection().build_v1().map_err(reflection_err)?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(reflection_err)?;
    // HTTP/2's default 64 kB windows made a chunk of a few hundred kB wait for a round trip of
    // WINDOW_UPDATEs per 64 kB; bounded here so that a peer still cannot park more than a few
    // messages' worth in a connection's buffers.
    let lim = &opts.limits;
    let mut builder = Server::builder()
        .initial_stream_window_size(Some(STREAM_WINDOW))
        .initial_connection_window_size(Some(CONNECTION_WINDOW))
        .max_concurrent_streams(Some(lim.max_streams_per_connection))
        .http2_keepalive_interval(Some(lim.keepalive_interval))
        .http2_keepalive_timeout(Some(lim.keepalive_timeout))
        .timeout(lim.unary_timeout)
        .layer(crate::inflight::InFlightLayer::new(
            crate::inflight::Budget::new(lim.inflight),
        ));
    if let Some((cert, key)) = &opts.tls {
        let mut tls = ServerTlsConfig::new()
            .identity(Identity::from_pem(cert, key))
            .timeout(lim.tls_handshake_timeout);
        if let Some(ca) = &opts.tls_client_ca {
            // Optional at the handshake (health probes hold no client certificate); `Auth`
            // requires one for every Learner and Policy RPC.
            tls = tls
                .client_ca_root(Certificate::from_pem(ca))
                .client_auth_optional(true);
        }
        builder = builder.tls_config(tls).map_err(|e| ServerError::Tls {
            reason: e.to_string(),
        })?;
    } else if opts.tls_client_ca.is_some() {
        return Err(ServerError::ClientCaWithoutTls);
    }
    // Act requests are size-checked in the handler (to answer RESOURCE_EXHAUSTED); tonic's own
    // limit sits above ours so that check is reached.
    let policy_server = pb::policy_server::PolicyServer::new(policy)
        .max_decoding_message_size(2 * MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut router = builder
        .add_service(health_svc)
        // Reflection describes the services to whoever may call them: behind the same token
        // and client certificate; health alone stays open, for probes.
        .add_service(tonic::service::interceptor::InterceptedService::new(
            reflection_v1,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            reflection_v1alpha,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            policy_server,
            auth.clone(),
        ));
    if let Some(l) = learner {
        let learner_server = pb::learner_server::LearnerServer::new(l)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        router = router.add_service(tonic::service::interceptor::InterceptedService::new(
            learner_server,
            auth,
        ));
    }
    eprintln!("listening on {bound}");
    // Nagle's algorithm holding back the tail of a response that spans two segments, until the
    // peer's delayed ACK (~40 ms) arrives, made Register take 44 ms: every accepted connection
    // gets TCP_NODELAY. A connection past the cap is closed at once.
    let open = Arc::new(AtomicUsize::new(0));
    let cap = lim.max_connections.max(1);
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |s| {
        let s = match s.and_then(|s| s.set_nodelay(true).map(|_| s)) {
            Ok(s) => s,
            Err(e) => return Some(Err(e)),
        };
        if open.fetch_add(1, Ordering::SeqCst) >= cap {
            open.fetch_sub(1, Ordering::SeqCst);
            ::metrics::counter!(crate::metrics::CONNECTIONS_REFUSED).increment(1);
            tracing::debug!("connection refused: {cap} are open");
            return None;
        }
        Some(Ok(Counted {
            inner: s,
            open: open.clone(),
        }))
    });
    router
        .serve_with_incoming_shutdown(incoming, stop.cancelled_owned())
        .await
        .map_err(|e| ServerError::Serve {
            reason: e.to_string(),
        })
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// An accepted connection that counts itself among the open ones while it lives.
struct Counted {
    inner: tokio::net::TcpStream,
    open: Arc<AtomicUsize>,
}

impl Drop for Counted {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::SeqCst);
    }
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

impl tokio::io::AsyncRead for Counted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for Counted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}
