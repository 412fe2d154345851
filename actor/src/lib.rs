//! boxpush-actor: the rollout actor process.
//!
//! - [`client`]: connecting to the learner (TLS, mutual TLS, bearer token) and capped
//!   exponential backoff.
//! - [`run`]: the actor loop: register, watch weights, collect chunks with the shared rollout
//!   code, stream them with ack-paced backpressure, re-register when the learner forgets the
//!   session, reconnect on transient failures, stop with a plain message on errors retrying
//!   cannot fix, exit cleanly when the run completes, flush on shutdown.
//! - [`metrics`]: the actor's Prometheus series (the learner's are in the server crate).

pub mod client;
pub mod metrics;
pub mod run;

/// Errors of the actor process. [`ActorError::is_transient`] sorts them by what to do: back
/// off and retry, or stop with the message.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The learner refused the token.
    #[error(
        "the learner refused the actor's credentials ({detail}); pass the learner's token with --token or BOXPUSH_TOKEN"
    )]
    Unauthenticated { detail: String },
    /// The learner refused the actor for a reason retrying cannot fix (another protocol
    /// version, permission denied).
    #[error("the learner refused the actor: {detail}")]
    Refused { detail: String },
    /// A TLS certificate failed verification, or the learner refused this client's.
    #[error("{advice}")]
    Certificate { advice: String },
    /// The learner URL does not parse.
    #[error("bad URL `{url}`: {reason}")]
    BadUrl { url: String, reason: String },
    /// TLS options with a plain `http://` URL.
    #[error("TLS options were given but the URL `{url}` is plain http://; use https://")]
    TlsOverPlainHttp { url: String },
    /// An `https://` URL without a CA to verify the learner with.
    #[error("`{url}` is https:// but no --tls-ca was given to verify the learner with")]
    HttpsWithoutCa { url: String },
    /// TLS settings the client library refused.
    #[error("bad TLS settings: {reason}")]
    TlsSettings { reason: String },
    /// A token that cannot travel as gRPC metadata.
    #[error("the token is not valid ASCII metadata")]
    BadToken,
    /// The learner's rollout config cannot be read by this build.
    #[error("the learner sent a config this actor cannot read: {reason}")]
    BadConfig { reason: String },
    /// A gRPC call failed in a way a reconnect may fix (unavailable, overloaded, restarting).
    #[error("{code:?}: {detail}")]
    Rpc { code: tonic::Code, detail: String },
    /// The connection could not be made or broke.
    #[error("transport: {detail}")]
    Transport { detail: String },
    /// A stream of the session ended or went silent.
    #[error("{what}")]
    Disconnected { what: &'static str },
    /// The learner forgot this session (it expired, or the learner restarted).
    #[error("the learner does not know this session; registering again")]
    UnknownSession,
    /// The curriculum moved on: the actor registers again for the new stage's config.
    #[error("curriculum moved to stage {stage}; registering again")]
    StageChanged { stage: u32 },
    /// The actor's own side failed (its envs or its policy copy), not the learner.
    #[error("actor failed locally: {0}")]
    Local(#[from] boxpush_policy::PolicyError),
}

impl ActorError {
    /// Whether backing off and retrying may help.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::Rpc { .. }
                | Self::Transport { .. }
                | Self::Disconnected { .. }
                | Self::UnknownSession
                | Self::StageChanged { .. }
        )
    }
}

impl From<tonic::Status> for ActorError {
    fn from(s: tonic::Status) -> Self {
        use tonic::Code;
        // A transport failure inside an RPC (a TLS alert from the server, say) is a bare
        // "transport error" Status whose cause is in its source chain.
        let chain = error_chain(&s);
        let detail = chain.clone();
        match s.code() {
            Code::Unauthenticated => Self::Unauthenticated { detail },
            Code::PermissionDenied | Code::FailedPrecondition => Self::Refused { detail },
            // A TLS handshake that the server rejected (mutual TLS without a client
            // certificate) surfaces as UNAVAILABLE/UNKNOWN with the rustls reason inside.
            _ if is_certificate_problem(&chain) => Self::Certificate {
                advice: certificate_advice(&chain, None),
            },
            code => Self::Rpc { code, detail },
        }
    }
}

impl From<tonic::transport::Error> for ActorError {
    fn from(e: tonic::transport::Error) -> Self {
        let detail = error_chain(&e);
        if is_certificate_problem(&detail) {
            Self::Certificate {
                advice: certificate_advice(&detail, None),
            }
        } else {
            Self::Transport { detail }
        }
    }
}

/// tonic's Display is just "transport error"; the source chain says what happened.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut msg = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        let part = s.to_string();
        if !msg.contains(&part) {
            msg.push_str(": ");
            msg.push_str(&part);
        }
        src = s.source();
    }
    msg
}

/// Whether an error text is a TLS certificate or handshake failure (which retrying cannot
/// fix), as rustls words them.
pub fn is_certificate_problem(msg: &str) -> bool {
    [
        "invalid peer certificate",
        "CaUsedAsEndEntity",
        "UnknownIssuer",
        "NotValidForName",
        "certificate expired",
        "Expired",
        "BadSignature",
        "UnsupportedCertVersion",
        "peer sent no certificates",
        "CertificateRequired",
        "certificate required",
        "unknown ca",
        "UnknownCA",
        "bad certificate",
        "BadCertificate",
        "invalid certificate",
        "no certificates",
    ]
    .iter()
    .any(|p| msg.contains(p))
}

/// The innermost quoted reason of an error chain (rustls' own words), or the whole text.
fn reason(msg: &str) -> &str {
    if let Some(i) = msg.rfind("error: \"") {
        let rest = &msg[i + 8..];
        if let Some(j) = rest.find('"') {
            return &rest[..j];
        }
    }
    msg
}

/// One plain sentence (or two) on what went wrong with a certificate and what to do.
pub fn certificate_advice(msg: &str, ca: Option<&str>) -> String {
    let why = reason(msg);
    let make = "Make a CA and certificates with `boxpush certs --out DIR --hosts learner,localhost,127.0.0.1";
    if msg.contains("CertificateRequired")
        || msg.contains("certificate required")
        || msg.contains("peer sent no certificates")
    {
        return format!(
            "TLS failed: the learner requires a client certificate (mutual TLS) and this client sent none ({why}). {make} --client NAME` and pass --tls-cert DIR/NAME.pem --tls-key DIR/NAME-key.pem"
        );
    }
    if msg.contains("BadCertificate")
        || msg.contains("bad certificate")
        || msg.contains("unknown ca")
        || msg.contains("UnknownCA")
    {
        return format!(
            "TLS failed: the learner refused this client's certificate ({why}): it must be signed by the CA the learner was given with --tls-client-ca. {make} --client NAME` and use DIR/NAME.pem with the learner's --tls-client-ca DIR/ca.pem"
        );
    }
    let which = ca.map_or_else(
        || "the learner's certificate".to_string(),
        |p| format!("the learner's certificate (checked against --tls-ca {p})"),
    );
    let cause = if msg.contains("CaUsedAsEndEntity") {
        "the learner presents a CA certificate as its own server certificate (a self-signed certificate from `openssl req -x509` is one); TLS needs a server certificate signed by a CA"
    } else if msg.contains("UnknownIssuer") {
        "it is not signed by the CA given to this client"
    } else if msg.contains("NotValidForName") {
        "it does not name the host this client connected to (its subject alternative names must include it)"
    } else if msg.contains("xpired") {
        "it has expired"
    } else {
        "it failed verification"
    };
    format!(
        "TLS failed: {which} was refused because {cause} ({why}). {make}`, start the learner with --tls-cert DIR/server.pem --tls-key DIR/server-key.pem, and give clients --tls-ca DIR/ca.pem"
    )
}
