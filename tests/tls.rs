//! TLS over real processes: certificates from `boxpush certs` work for the learner, actors,
//! `boxpush act`, grpcurl 1.8 and a Python grpcio client; a certificate rustls refuses ends an
//! actor at once with advice; mutual TLS refuses actors without a client certificate and
//! still answers health probes.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::*;

fn boxpush(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args(args)
        .env_remove("BOXPUSH_TOKEN")
        .output()
        .unwrap()
}

fn certs(dir: &Path, extra: &[&str]) -> PathBuf {
    let out = dir.join("certs");
    let mut args = vec![
        "certs",
        "--out",
        out.to_str().unwrap(),
        "--hosts",
        "localhost,127.0.0.1",
        "--days",
        "2",
    ];
    args.extend_from_slice(extra);
    let r = boxpush(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    out
}

fn tls_learner(port: u16, dir: &Path, c: &Path, extra: &[&str]) -> Proc {
    let (cert, key) = (c.join("server.pem"), c.join("server-key.pem"));
    let mut args = vec![
        "--tls-cert",
        cert.to_str().unwrap(),
        "--tls-key",
        key.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    learner(port, dir, &args)
}

#[test]
fn certs_are_written_once_with_private_keys() {
    let dir = tmp("certs-cmd");
    let c = certs(&dir, &["--client", "actor1"]);
    for f in [
        "ca.pem",
        "ca-key.pem",
        "server.pem",
        "server-key.pem",
        "actor1.pem",
        "actor1-key.pem",
    ] {
        assert!(c.join(f).is_file(), "{f}");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        for f in ["ca-key.pem", "server-key.pem", "actor1-key.pem"] {
            let mode = std::fs::metadata(c.join(f)).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{f}");
        }
    }
    let again = boxpush(&[
        "certs",
        "--out",
        c.to_str().unwrap(),
        "--hosts",
        "localhost",
    ]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    let forced = boxpush(&[
        "certs",
        "--out",
        c.to_str().unwrap(),
        "--hosts",
        "localhost",
        "--force",
    ]);
    assert!(forced.status.success());
}

#[test]
fn certificates_from_boxpush_certs_work_for_every_client() {
    let dir = tmp("tls-ok");
    let c = certs(&dir, &[]);
    let ca = c.join("ca.pem");
    let port = free_port();
    let _l = tls_learner(port, &dir, &c, &["--token", "T"]);
    let url = format!("https://localhost:{port}");
    let actor = |id: &str| {
        spawn(
            &[
                "actor",
                "--learner",
                &url,
                "--id",
                id,
                "--tls-ca",
                ca.to_str().unwrap(),
                "--token",
                "T",
            ],
            &dir.join(format!("{id}.log")),
        )
    };
    let a0 = actor("a0");
    let a1 = actor("a1");
    wait_until(90, "both actors training over TLS", || {
        applied_version(&a0.log_text()) >= 2 && applied_version(&a1.log_text()) >= 2
    });
    let act = boxpush(&[
        "act",
        "--policy",
        &url,
        "--tls-ca",
        ca.to_str().unwrap(),
        "--token",
        "T",
        "--describe",
    ]);
    let text = String::from_utf8_lossy(&act.stdout);
    assert!(act.status.success() && text.contains("push-one"), "{text}");
    // grpcurl 1.8 with the CA.
    let out = Command::new(tool("grpcurl"))
        .args([
            "-cacert",
            ca.to_str().unwrap(),
            "-H",
            "authorization: Bearer T",
            &format!("localhost:{port}"),
            "boxpush.v1.Policy/GetPolicyInfo",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("push-one"),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A Python grpcio client that knows only the .proto.
    let proto = Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/boxpush/v1/boxpush.proto");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/policy_client.py");
    let out = Command::new(tool("python"))
        .args([
            script.to_str().unwrap(),
            "--proto",
            proto.to_str().unwrap(),
            "--target",
            &format!("localhost:{port}"),
            "--ca",
            ca.to_str().unwrap(),
            "--token",
            "T",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v["scenario"], "push-one");
    assert_eq!(v["actions"].as_array().unwrap().len(), 2);
    let streamed = v["streamed_actions"].as_array().unwrap();
    assert_eq!(streamed.len(), 3, "{text}");
    assert!(
        streamed.iter().all(|a| a.as_array().unwrap().len() == 2),
        "{text}"
    );
}

#[test]
fn a_self_signed_ca_as_server_certificate_ends_the_actor_with_advice() {
    let dir = tmp("tls-selfsigned");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    // Exactly what a user makes "the usual way".
    let ok = Command::new("openssl")
        .args([
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            key.to_str().unwrap(),
            "-out",
            cert.to_str().unwrap(),
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ])
        .stderr(std::process::Stdio::null())
        .status()
        .expect("openssl is needed for this test");
    assert!(ok.success());
    let port = free_port();
    let _l = learner(
        port,
        &dir,
        &[
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ],
    );
    // Wait until the learner listens, so the failure is the certificate, not a refusal.
    let addr = format!("127.0.0.1:{port}");
    wait_until(30, "the learner to listen", || {
        std::net::TcpStream::connect(&addr).is_ok()
    });
    let start = Instant::now();
    let mut a = spawn(
        &[
            "actor",
            "--learner",
            &format!("https://127.0.0.1:{port}"),
            "--tls-ca",
            cert.to_str().unwrap(),
        ],
        &dir.join("a.log"),
    );
    let st = wait_exit(&mut a, 10).expect("the actor kept retrying a certificate error");
    assert!(!st.success());
    assert!(start.elapsed() < Duration::from_secs(10));
    let log = a.log_text();
    assert!(
        log.contains("CA certificate as its own server certificate")
            && log.contains("boxpush certs")
            && log.contains(cert.to_str().unwrap()),
        "{log}"
    );
}

#[test]
fn mutual_tls_refuses_actors_without_a_client_certificate() {
    let dir = tmp("mtls");
    let c = certs(&dir, &["--client", "actor1"]);
    let ca = c.join("ca.pem");
    let port = free_port();
    let _l = tls_learner(port, &dir, &c, &["--tls-client-ca", ca.to_str().unwrap()]);
    let addr = format!("127.0.0.1:{port}");
    wait_until(30, "the learner to listen", || {
        std::net::TcpStream::connect(&addr).is_ok()
    });
    let url = format!("https://localhost:{port}");
    // A probe holds no client certificate: health answers it, and nothing else does.
    let probe = std::process::Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args(["health", "--addr", &url, "--tls-ca", ca.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        probe.status.success(),
        "{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let mut anon = spawn(
        &[
            "actor",
            "--learner",
            &url,
            "--id",
            "anon",
            "--tls-ca",
            ca.to_str().unwrap(),
        ],
        &dir.join("anon.log"),
    );
    let st = wait_exit(&mut anon, 20).expect("an actor without a client certificate kept going");
    assert!(!st.success());
    let log = anon.log_text();
    assert!(log.contains("client certificate"), "{log}");
    let (cert, key) = (c.join("actor1.pem"), c.join("actor1-key.pem"));
    let ok = spawn(
        &[
            "actor",
            "--learner",
            &url,
            "--id",
            "actor1",
            "--tls-ca",
            ca.to_str().unwrap(),
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ],
        &dir.join("actor1.log"),
    );
    wait_until(90, "the certified actor to train", || {
        applied_version(&ok.log_text()) >= 2
    });
}
