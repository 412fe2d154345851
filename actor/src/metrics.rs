//! The actor's Prometheus series (recorded through the `metrics` facade: no-ops unless the
//! process installed an exporter, as `boxpush actor --metrics-listen` does). The learner's
//! series, and the exporter both processes use, are the server crate's `metrics`.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Instant;

/// Env steps collected and sent (counter).
pub const ENV_STEPS: &str = "boxpush_actor_env_steps_total";
/// Trajectory chunks sent (counter).
pub const CHUNKS_SENT: &str = "boxpush_actor_chunks_sent_total";
/// Chunks the learner rejected (counter).
pub const CHUNKS_REJECTED: &str = "boxpush_actor_chunks_rejected_total";
/// Time from sending a chunk to its ack (histogram, seconds).
pub const ACK_LATENCY: &str = "boxpush_actor_ack_latency_seconds";
/// Reconnects after a transient failure (counter).
pub const RECONNECTS: &str = "boxpush_actor_reconnects_total";
/// The policy version the actor acts with (gauge).
pub const POLICY_VERSION: &str = "boxpush_actor_policy_version";

/// Histogram buckets for [`ACK_LATENCY`] (seconds).
pub const ACK_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

/// Registers help texts and creates every series at zero, so a scrape lists them all from the
/// start.
pub fn describe() {
    use metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
    describe_counter!(
        ENV_STEPS,
        Unit::Count,
        "Env steps collected and sent to the learner"
    );
    describe_counter!(CHUNKS_SENT, Unit::Count, "Trajectory chunks sent");
    describe_counter!(CHUNKS_REJECTED, Unit::Count, "Chunks the learner rejected");
    describe_histogram!(
        ACK_LATENCY,
        Unit::Seconds,
        "Time from sending a chunk to its ack"
    );
    describe_counter!(
        RECONNECTS,
        Unit::Count,
        "Reconnects after a transient failure"
    );
    describe_gauge!(POLICY_VERSION, "Policy version the actor acts with");
    metrics::counter!(ENV_STEPS).absolute(0);
    metrics::counter!(CHUNKS_SENT).absolute(0);
    metrics::counter!(CHUNKS_REJECTED).absolute(0);
    metrics::counter!(RECONNECTS).absolute(0);
    metrics::gauge!(POLICY_VERSION).set(0.0);
}

/// Chunks awaiting their ack: id, send time and env steps.
#[derive(Default)]
pub struct InFlight(Mutex<VecDeque<(u64, Instant, u64)>>);

impl InFlight {
    /// Notes that chunk `id` of `steps` env steps was sent now.
    pub fn sent(&self, id: u64, steps: u64) {
        let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        q.push_back((id, Instant::now(), steps));
        while q.len() > 1024 {
            q.pop_front();
        }
    }

    /// Records the ack latency of chunk `id` (and forgets chunks before it); returns its env
    /// steps when it was in flight.
    pub fn acked(&self, id: u64) -> Option<u64> {
        let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        while let Some(&(front, at, steps)) = q.front() {
            if front > id {
                break;
            }
            q.pop_front();
            if front == id {
                metrics::histogram!(ACK_LATENCY).record(at.elapsed().as_secs_f64());
                return Some(steps);
            }
        }
        None
    }
}
