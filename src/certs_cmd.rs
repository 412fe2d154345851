//! `boxpush certs`: a private CA and certificates signed by it, for TLS in one command.
//!
//! rustls (the TLS stack of every boxpush client and server) refuses a CA certificate used as
//! a server's own certificate, which is exactly what `openssl req -x509` makes; this command
//! makes what TLS needs instead: a CA (`ca.pem`, `ca-key.pem`), a server certificate for the
//! given hosts signed by it (`server.pem`, `server-key.pem`), and optionally client
//! certificates for mutual TLS (`<name>.pem`, `<name>-key.pem`). Every file is written
//! atomically, keys with mode 0600 from their first byte, and nothing is overwritten without
//! `--force`. The CA has path length 0: it signs end-entity certificates only.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// `boxpush certs`.
#[derive(Args, Debug)]
pub struct CertsArgs {
    /// Folder to write the files into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Host names and IP addresses the server certificate is valid for, comma-separated
    /// (its subject alternative names), e.g. `boxpush-learner,localhost,127.0.0.1` (the name
    /// clients dial: the Kubernetes Service, the compose service `learner`).
    #[arg(long, value_delimiter = ',', required = true)]
    pub hosts: Vec<String>,
    /// Validity in days.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// Also write a client certificate with this name (for mutual TLS); repeatable.
    #[arg(long = "client", value_name = "NAME")]
    pub clients: Vec<String>,
    /// Overwrite existing files.
    #[arg(long)]
    pub force: bool,
}

/// Writes one file atomically: a key with mode 0600 from its first byte, a certificate
/// readable by all (a temporary name beside it, then a rename, also over an old file with
/// `--force`).
fn write_file(path: &Path, text: &str, secret: bool) -> Result<()> {
    if secret {
        boxpush_learner::private::write(path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    } else {
        let tmp = path.with_extension("pem.tmp");
        std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn validity(p: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::minutes(5);
    p.not_after = now + time::Duration::days(i64::from(days));
}

/// Writes the CA, server and client certificates; returns the files written.
pub fn make(a: &CertsArgs) -> Result<Vec<PathBuf>> {
    if a.hosts.iter().any(|h| h.trim().is_empty()) {
        bail!("--hosts has an empty entry");
    }
    if a.days == 0 {
        bail!("--days must be at least 1");
    }
    for c in &a.clients {
        if c.is_empty()
            || !c
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch))
        {
            bail!("--client `{c}`: use letters, digits, '-', '_' or '.' (it names the files)");
        }
        if ["ca", "server"].contains(&c.as_str()) {
            bail!("--client `{c}` would overwrite the {c} files; pick another name");
        }
    }
    let mut names = vec!["ca.pem", "ca-key.pem", "server.pem", "server-key.pem"]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
    for c in &a.clients {
        names.push(format!("{c}.pem"));
        names.push(format!("{c}-key.pem"));
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if !a.force
        && let Some(existing) = names.iter().map(|n| a.out.join(n)).find(|p| p.exists())
    {
        bail!(
            "{} exists; pass --force to overwrite the certificates in {}",
            existing.display(),
            a.out.display()
        );
    }

    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    // Path length 0: the CA signs end-entity certificates only, never another CA.
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.distinguished_name
        .push(DnType::CommonName, "boxpush private CA");
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    validity(&mut ca, a.days);
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::from_params(&ca, &ca_key);

    let mut server = CertificateParams::new(a.hosts.clone())?;
    server
        .distinguished_name
        .push(DnType::CommonName, a.hosts[0].clone());
    server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    server.key_usages = vec![
        KeyUsagePurpose::DigitalSignature,
        KeyUsagePurpose::KeyEncipherment,
    ];
    validity(&mut server, a.days);
    let server_key = KeyPair::generate()?;
    let server_cert = server.signed_by(&server_key, &issuer)?;

    let mut written = Vec::new();
    let mut put = |name: &str, text: String, secret: bool| -> Result<()> {
        let p = a.out.join(name);
        write_file(&p, &text, secret)?;
        written.push(p);
        Ok(())
    };
    put("ca.pem", ca_cert.pem(), false)?;
    put("ca-key.pem", ca_key.serialize_pem(), true)?;
    put("server.pem", server_cert.pem(), false)?;
    put("server-key.pem", server_key.serialize_pem(), true)?;
    for c in &a.clients {
        let mut client = CertificateParams::new(Vec::<String>::new())?;
        client
            .distinguished_name
            .push(DnType::CommonName, c.clone());
        client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        client.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        validity(&mut client, a.days);
        let key = KeyPair::generate()?;
        let cert = client.signed_by(&key, &issuer)?;
        put(&format!("{c}.pem"), cert.pem(), false)?;
        put(&format!("{c}-key.pem"), key.serialize_pem(), true)?;
    }
    Ok(written)
}

/// Runs `boxpush certs`.
pub fn certs(a: CertsArgs) -> Result<()> {
    let written = make(&a)?;
    for p in &written {
        println!("{}", p.display());
    }
    let d = a.out.display();
    eprintln!(
        "learner: --tls-cert {d}/server.pem --tls-key {d}/server-key.pem{}\nclients: --tls-ca {d}/ca.pem (and https://HOST:PORT with a host from --hosts){}",
        if a.clients.is_empty() {
            String::new()
        } else {
            format!(" --tls-client-ca {d}/ca.pem")
        },
        a.clients
            .first()
            .map(|c| format!(" --tls-cert {d}/{c}.pem --tls-key {d}/{c}-key.pem"))
            .unwrap_or_default()
    );
    Ok(())
}
