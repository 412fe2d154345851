//! The memory that messages still arriving may hold, bounded per connection and in total.
//!
//! tonic buffers a gRPC message until its last byte has arrived, so a peer that announces
//! large messages and sends them slowly makes the server hold their bytes. This layer reads the
//! gRPC framing of every request body as it passes (a 5-byte header: a flag and the message
//! length), reserves each message's length from two budgets (its connection's and the
//! server's) when its header arrives, and gives it back when the message's last byte has passed
//! (tonic then decodes it, which [`boxpush_proto::bounded`] bounds at 4× its size) or the
//! request ends. A message that would overdraw either budget ends its call with
//! RESOURCE_EXHAUSTED before its body is buffered.
//!
//! Beyond the budgets, a connection can hold only what HTTP/2 flow control lets a peer send
//! before the server reads it: [`crate::transport::CONNECTION_WINDOW`].

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use bytes::{Buf, Bytes};
use http_body::{Body as HttpBody, Frame};
use tonic::Status;
use tonic::body::Body;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

/// The two budgets, in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InFlightLimits {
    /// Bytes of partly received messages one connection may hold.
    pub per_connection: usize,
    /// Bytes of partly received messages all connections together may hold.
    pub total: usize,
}

impl Default for InFlightLimits {
    fn default() -> Self {
        Self {
            per_connection: 96 << 20,
            total: 256 << 20,
        }
    }
}

#[derive(Debug, Default)]
struct Held {
    total: usize,
    per_connection: HashMap<Option<SocketAddr>, usize>,
}

/// The shared budgets.
#[derive(Debug)]
pub struct Budget {
    limits: InFlightLimits,
    held: Mutex<Held>,
}

impl Budget {
    /// Budgets of `limits`, nothing held.
    pub fn new(limits: InFlightLimits) -> Arc<Self> {
        Arc::new(Self {
            limits,
            held: Mutex::new(Held::default()),
        })
    }

    fn held(&self) -> std::sync::MutexGuard<'_, Held> {
        self.held
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Reserves `n` bytes for connection `conn`, or says which budget it would overdraw.
    fn reserve(&self, conn: Option<SocketAddr>, n: usize) -> Result<(), Status> {
        let mut h = self.held();
        let mine = h.per_connection.get(&conn).copied().unwrap_or(0);
        if mine + n > self.limits.per_connection {
            return Err(Status::resource_exhausted(format!(
                "a message of {n} bytes would make this connection hold more than {} bytes of messages still arriving",
                self.limits.per_connection
            )));
        }
        if h.total + n > self.limits.total {
            return Err(Status::resource_exhausted(format!(
                "a message of {n} bytes would make the server hold more than {} bytes of messages still arriving; try again later",
                self.limits.total
            )));
        }
        h.total += n;
        *h.per_connection.entry(conn).or_insert(0) += n;
        Ok(())
    }

    fn release(&self, conn: Option<SocketAddr>, n: usize) {
        if n == 0 {
            return;
        }
        let mut h = self.held();
        h.total = h.total.saturating_sub(n);
        if let Some(c) = h.per_connection.get_mut(&conn) {
            *c = c.saturating_sub(n);
            if *c == 0 {
                h.per_connection.remove(&conn);
            }
        }
    }

    /// Bytes held now (all connections).
    pub fn total_held(&self) -> usize {
        self.held().total
    }
}

/// A tower layer that meters every request body against a [`Budget`].
#[derive(Clone, Debug)]
pub struct InFlightLayer {
    budget: Arc<Budget>,
}

impl InFlightLayer {
    /// A layer drawing on `budget`.
    pub fn new(budget: Arc<Budget>) -> Self {
        Self { budget }
    }
}

impl<S> tower_layer::Layer<S> for InFlightLayer {
    type Service = InFlightService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        InFlightService {
            inner,
            budget: self.budget.clone(),
        }
    }
}

/// The service of [`InFlightLayer`].
#[derive(Clone, Debug)]
pub struct InFlightService<S> {
    inner: S,
    budget: Arc<Budget>,
}

impl<S> tower_service::Service<http::Request<Body>> for InFlightService<S>
where
    S: tower_service::Service<http::Request<Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let ext = req.extensions();
        let conn = ext
            .get::<TcpConnectInfo>()
            .and_then(TcpConnectInfo::remote_addr)
            .or_else(|| {
                ext.get::<TlsConnectInfo<TcpConnectInfo>>()
                    .and_then(|i| i.get_ref().remote_addr())
            });
        let budget = self.budget.clone();
        self.inner.call(req.map(|inner| {
            Body::new(Metered {
                inner,
                budget,
                conn,
                header: [0; 5],
                header_len: 0,
                remaining: 0,
                held: 0,
                failed: false,
            })
        }))
    }
}

/// A request body that reserves each message's bytes while the message is arriving.
struct Metered {
    inner: Body,
    budget: Arc<Budget>,
    conn: Option<SocketAddr>,
    header: [u8; 5],
    header_len: usize,
    /// Bytes of the current message still to come.
    remaining: usize,
    /// Bytes reserved for it.
    held: usize,
    failed: bool,
}

impl Metered {
    /// Follows the framing through `data`; an error when a message overdraws a budget.
    fn track(&mut self, data: &Bytes) -> Result<(), Status> {
        let mut buf = data.clone();
        while buf.has_remaining() {
            if self.remaining > 0 {
                let n = self.remaining.min(buf.remaining());
                buf.advance(n);
                self.remaining -= n;
                if self.remaining == 0 {
                    self.budget
                        .release(self.conn, std::mem::take(&mut self.held));
                }
                continue;
            }
            let n = (5 - self.header_len).min(buf.remaining());
            buf.copy_to_slice(&mut self.header[self.header_len..self.header_len + n]);
            self.header_len += n;
            if self.header_len == 5 {
                self.header_len = 0;
                let len = u32::from_be_bytes([
                    self.header[1],
                    self.header[2],
                    self.header[3],
                    self.header[4],
                ]) as usize;
                if len > 0 {
                    self.budget.reserve(self.conn, len)?;
                    self.held = len;
                    self.remaining = len;
                }
            }
        }
        Ok(())
    }
}

impl Drop for Metered {
    fn drop(&mut self) {
        self.budget
            .release(self.conn, std::mem::take(&mut self.held));
    }
}

impl HttpBody for Metered {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        if self.failed {
            return Poll::Ready(None);
        }
        let frame = match Pin::new(&mut self.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(f))) => f,
            Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e))),
            Poll::Ready(None) => return Poll::Ready(None),
            Poll::Pending => return Poll::Pending,
        };
        if let Some(data) = frame.data_ref()
            && let Err(status) = self.track(data)
        {
            self.failed = true;
            let held = std::mem::take(&mut self.held);
            self.budget.release(self.conn, held);
            ::metrics::counter!(crate::metrics::INFLIGHT_REFUSED).increment(1);
            tracing::debug!(conn = ?self.conn, "{}", status.message());
            return Poll::Ready(Some(Err(status)));
        }
        Poll::Ready(Some(Ok(frame)))
    }

    fn is_end_stream(&self) -> bool {
        self.failed || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn framed(len: u32) -> Vec<u8> {
        let mut v = vec![0u8];
        v.extend_from_slice(&len.to_be_bytes());
        v.extend(std::iter::repeat_n(7u8, len as usize));
        v
    }

    fn metered(budget: &Arc<Budget>, port: u16) -> Metered {
        Metered {
            inner: Body::empty(),
            budget: budget.clone(),
            conn: Some(SocketAddr::from(([127, 0, 0, 1], port))),
            header: [0; 5],
            header_len: 0,
            remaining: 0,
            held: 0,
            failed: false,
        }
    }

    #[test]
    fn a_message_holds_its_length_until_its_last_byte() {
        let budget = Budget::new(InFlightLimits {
            per_connection: 100,
            total: 150,
        });
        let mut a = metered(&budget, 1);
        let msg = Bytes::from(framed(80));
        // The header split across frames, then part of the body: 80 bytes held.
        a.track(&msg.slice(0..3)).unwrap();
        assert_eq!(budget.total_held(), 0);
        a.track(&msg.slice(3..40)).unwrap();
        assert_eq!(budget.total_held(), 80);
        // A second message on the same connection would overdraw its 100 bytes.
        let mut a2 = metered(&budget, 1);
        let e = a2.track(&Bytes::from(framed(30))).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        // Another connection fits 70 more, not 71 (150 in total).
        let mut b = metered(&budget, 2);
        let e = b.track(&Bytes::from(framed(71)).slice(0..5)).unwrap_err();
        assert!(e.message().contains("server"), "{}", e.message());
        b.track(&Bytes::from(framed(70)).slice(0..5)).unwrap();
        assert_eq!(budget.total_held(), 150);
        drop(b);
        assert_eq!(
            budget.total_held(),
            80,
            "a dropped body gives its bytes back"
        );
        // The rest of the first message, and the header of the next in the same frame.
        let mut rest = msg.slice(40..).to_vec();
        rest.extend_from_slice(&framed(10)[..5]);
        a.track(&Bytes::from(rest)).unwrap();
        assert_eq!(budget.total_held(), 10);
        drop(a);
        assert_eq!(budget.total_held(), 0);
    }
}
