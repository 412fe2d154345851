//! `boxpush health`: a `grpc.health.v1` client, the probe of a container that holds nothing
//! but the boxpush binary (kubelet's own gRPC probe speaks plaintext only, so it cannot probe
//! a learner with TLS on).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use boxpush_actor::client::Connect;
use clap::Args;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

use crate::args::runtime;

/// `boxpush health`.
#[derive(Args, Debug)]
pub struct HealthArgs {
    /// Server URL: http://HOST:PORT, or https://HOST:PORT with --tls-ca.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// CA certificate (PEM) that signed the server's certificate.
    #[arg(long, env = "BOXPUSH_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Service to ask about (empty: the server as a whole), e.g. `boxpush.v1.Learner`.
    #[arg(long, default_value = "")]
    pub service: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

/// Exits 0 when the service is SERVING; otherwise prints why and exits non-zero.
pub fn health(a: HealthArgs) -> Result<()> {
    let tls_ca = match &a.tls_ca {
        Some(p) => Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
        None => None,
    };
    let connect = Connect {
        url: a.addr.clone(),
        token: None,
        tls_ca,
        tls_ca_path: a.tls_ca.as_ref().map(|p| p.display().to_string()),
        tls_identity: None,
    };
    let limit = Duration::from_secs_f64(a.timeout.max(0.1));
    let status = runtime()?.block_on(async {
        tokio::time::timeout(limit, async {
            let channel = connect.plain_channel().await?;
            let r = HealthClient::new(channel)
                .check(HealthCheckRequest {
                    service: a.service.clone(),
                })
                .await
                .map_err(boxpush_actor::ActorError::from)?;
            Ok::<_, boxpush_actor::ActorError>(r.into_inner().status())
        })
        .await
    });
    let service = if a.service.is_empty() {
        "the server".to_string()
    } else {
        format!("service `{}`", a.service)
    };
    match status {
        Ok(Ok(ServingStatus::Serving)) => {
            println!("SERVING");
            Ok(())
        }
        Ok(Ok(other)) => bail!("{service} at {} is {}", a.addr, other.as_str_name()),
        Ok(Err(e)) => bail!("{service} at {}: {e}", a.addr),
        Err(_) => bail!("{service} at {} did not answer within {limit:?}", a.addr),
    }
}
