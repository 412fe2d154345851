//! Actor sessions: one per actor id, created by `Register`, named by a random token that every
//! chunk carries.
//!
//! Everything a peer can make the learner hold here is bounded, and no peer can push an honest
//! actor out:
//! - re-registering replaces the actor's old session;
//! - at most `max_sessions` live at once, and `max_sessions_per_peer` from one address;
//! - a session that sent a chunk or watched weights within the idle period is never evicted:
//!   when a cap is reached, the least recently seen *inactive* session goes (for the
//!   per-address cap, one from that address), and if every candidate is active the Register
//!   is refused;
//! - what the learner knows of an actor beyond its session (its strikes, a cool-down) is kept
//!   per actor id, so re-registering does not wipe it.

use std::collections::HashMap;
use std::net::IpAddr;
use std::time::{Duration, Instant};

/// One actor's session.
#[derive(Debug)]
pub struct Session {
    /// The actor's own id.
    pub actor_id: String,
    /// The address it registered from.
    pub peer: Option<IpAddr>,
    /// Smallest chunk id still acceptable (the high-water mark).
    pub next_chunk: u64,
    /// When it registered.
    pub registered: Instant,
    /// Its last accepted chunk or weights message (`None`: neither yet).
    pub last_active: Option<Instant>,
    /// `WatchWeights` streams open now, oldest first: an id and what ends the stream.
    watchers: std::collections::VecDeque<(u64, tokio_util::sync::CancellationToken)>,
}

impl Session {
    fn active(&self, now: Instant, idle: Duration) -> bool {
        !self.watchers.is_empty()
            || self
                .last_active
                .is_some_and(|t| now.duration_since(t) <= idle)
    }

    fn last_seen(&self) -> Instant {
        self.last_active.unwrap_or(self.registered)
    }
}

/// What outlives an actor's sessions.
#[derive(Debug, Default, Clone)]
pub struct ActorRecord {
    /// Chunks of this actor that made an update non-finite.
    pub strikes: u32,
    /// Refused (by `Register`) until then: its stream kept sending chunks that were rejected.
    pub cooldown_until: Option<Instant>,
    last_touched: Option<Instant>,
}

/// Why a Register was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RegisterRefusal {
    /// The actor is in a cool-down.
    CoolingDown { seconds: u64 },
    /// The peer address has its share of sessions.
    PeerFull { cap: usize },
    /// Every session is active and the cap is reached.
    Full { cap: usize },
}

impl std::fmt::Display for RegisterRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::CoolingDown { seconds } => write!(
                f,
                "this actor's chunks kept being rejected; it is refused for another {seconds} s"
            ),
            Self::PeerFull { cap } => write!(f, "{cap} sessions are registered from this address"),
            Self::Full { cap } => write!(f, "{cap} sessions are active; try again later"),
        }
    }
}

/// The session caps of [`Sessions::register`].
#[derive(Clone, Copy, Debug)]
pub struct Caps {
    /// Live sessions at most.
    pub sessions: usize,
    /// From one peer address.
    pub per_peer: usize,
    /// A session with no activity for this long is idle (evictable, then expired).
    pub idle: Duration,
}

/// Every live session, by token, plus each actor id's current token and record.
#[derive(Debug, Default)]
pub struct Sessions {
    by_token: HashMap<String, Session>,
    by_actor: HashMap<String, String>,
    records: HashMap<String, ActorRecord>,
}

impl Sessions {
    /// The session named by `token`.
    pub fn get_mut(&mut self, token: &str) -> Option<&mut Session> {
        self.by_token.get_mut(token)
    }

    /// Live sessions.
    pub fn len(&self) -> usize {
        self.by_token.len()
    }

    /// Whether none is live.
    pub fn is_empty(&self) -> bool {
        self.by_token.is_empty()
    }

    /// The record of `actor_id` (default when it has none).
    pub fn record(&self, actor_id: &str) -> ActorRecord {
        self.records.get(actor_id).cloned().unwrap_or_default()
    }

    fn record_mut(&mut self, actor_id: &str, cap: usize) -> &mut ActorRecord {
        if !self.records.contains_key(actor_id) && self.records.len() >= cap.max(16) {
            // Forget the record touched longest ago (records are few: one per actor id seen).
            if let Some(oldest) = self
                .records
                .iter()
                .min_by_key(|(_, r)| r.last_touched)
                .map(|(k, _)| k.clone())
            {
                self.records.remove(&oldest);
            }
        }
        let r = self.records.entry(actor_id.to_string()).or_default();
        r.last_touched = Some(Instant::now());
        r
    }

    /// Starts a session for `actor_id` from `peer` under `token`, replacing the actor's
    /// previous one, or refuses. Returns whether an old session was replaced and how many
    /// sessions were swept or evicted to make room.
    pub fn register(
        &mut self,
        actor_id: &str,
        peer: Option<IpAddr>,
        token: String,
        caps: Caps,
    ) -> Result<(bool, u64), RegisterRefusal> {
        let now = Instant::now();
        if let Some(until) = self.records.get(actor_id).and_then(|r| r.cooldown_until)
            && until > now
        {
            return Err(RegisterRefusal::CoolingDown {
                seconds: until.duration_since(now).as_secs().max(1),
            });
        }
        let old = self.by_actor.get(actor_id).cloned();
        let mut gone = self.sweep(caps.idle);
        if let Some(old) = &old {
            self.remove(old);
        }
        // This address's share first: its own least recently seen inactive session makes
        // room, so a flood from one address cycles through its own sessions and an honest
        // actor behind the same address still gets in.
        if peer.is_some() {
            while self.by_token.values().filter(|s| s.peer == peer).count() >= caps.per_peer.max(1)
            {
                let Some(victim) = self.inactive_victim(now, caps.idle, Some(peer)) else {
                    return Err(RegisterRefusal::PeerFull { cap: caps.per_peer });
                };
                self.remove(&victim);
                gone += 1;
            }
        }
        while self.by_token.len() >= caps.sessions.max(1) {
            // The least recently seen session that is not active; never an active one.
            let Some(victim) = self.inactive_victim(now, caps.idle, None) else {
                return Err(RegisterRefusal::Full { cap: caps.sessions });
            };
            self.remove(&victim);
            gone += 1;
        }
        self.by_actor.insert(actor_id.to_string(), token.clone());
        self.by_token.insert(
            token,
            Session {
                actor_id: actor_id.to_string(),
                peer,
                next_chunk: 0,
                registered: now,
                last_active: None,
                watchers: Default::default(),
            },
        );
        self.record_mut(actor_id, 2 * caps.sessions);
        Ok((old.is_some(), gone))
    }

    /// The least recently seen inactive session (from `peer`, when given).
    fn inactive_victim(
        &self,
        now: Instant,
        idle: Duration,
        peer: Option<Option<IpAddr>>,
    ) -> Option<String> {
        self.by_token
            .iter()
            .filter(|(_, s)| !s.active(now, idle) && peer.is_none_or(|p| s.peer == p))
            .min_by_key(|(_, s)| s.last_seen())
            .map(|(t, _)| t.clone())
    }

    /// Removes the session named by `token`.
    pub fn remove(&mut self, token: &str) {
        if let Some(s) = self.by_token.remove(token)
            && self.by_actor.get(&s.actor_id).is_some_and(|t| t == token)
        {
            self.by_actor.remove(&s.actor_id);
        }
    }

    /// Drops the sessions idle for longer than `idle` (and watching nothing). Returns how many
    /// went.
    pub fn sweep(&mut self, idle: Duration) -> u64 {
        let now = Instant::now();
        let stale: Vec<String> = self
            .by_token
            .iter()
            .filter(|(_, s)| s.watchers.is_empty() && now.duration_since(s.last_seen()) > idle)
            .map(|(t, _)| t.clone())
            .collect();
        for t in &stale {
            self.remove(t);
        }
        stale.len() as u64
    }

    /// Gives the session's actor a strike; returns the actor id and its strikes so far.
    pub fn strike(&mut self, token: &str, cap: usize) -> Option<(String, u32)> {
        let actor = self.by_token.get(token)?.actor_id.clone();
        let r = self.record_mut(&actor, cap);
        r.strikes += 1;
        Some((actor, r.strikes))
    }

    /// Ends the session named by `token` and refuses its actor for `cooldown`.
    pub fn cool_down(&mut self, token: &str, cooldown: Duration, cap: usize) -> Option<String> {
        let actor = self.by_token.get(token)?.actor_id.clone();
        self.remove(token);
        self.record_mut(&actor, cap).cooldown_until = Some(Instant::now() + cooldown);
        Some(actor)
    }

    /// Adds a `WatchWeights` stream to the session, ending its oldest one when the session
    /// already has `cap` (a reconnected actor's stale stream). Returns what ends the new
    /// stream, or `None` for an unknown session.
    pub fn watch(
        &mut self,
        token: &str,
        id: u64,
        cap: u32,
    ) -> Option<tokio_util::sync::CancellationToken> {
        let s = self.by_token.get_mut(token)?;
        let end = tokio_util::sync::CancellationToken::new();
        s.watchers.push_back((id, end.clone()));
        while s.watchers.len() > cap.max(1) as usize {
            if let Some((_, old)) = s.watchers.pop_front() {
                old.cancel();
            }
        }
        s.last_active = Some(Instant::now());
        Some(end)
    }

    /// Takes stream `id` out of the session's watchers (it ended).
    pub fn unwatch(&mut self, token: &str, id: u64) {
        if let Some(s) = self.by_token.get_mut(token) {
            s.watchers.retain(|(w, _)| *w != id);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn caps(sessions: usize, per_peer: usize) -> Caps {
        Caps {
            sessions,
            per_peer,
            idle: Duration::from_secs(120),
        }
    }

    #[test]
    fn a_register_flood_never_evicts_an_active_session() {
        let mut s = Sessions::default();
        let honest: IpAddr = "10.0.0.1".parse().unwrap();
        let squatter: IpAddr = "10.0.0.2".parse().unwrap();
        s.register("honest", Some(honest), "h".into(), caps(4, 8))
            .unwrap();
        s.get_mut("h").unwrap().last_active = Some(Instant::now());
        for i in 0..1000 {
            // Register-only sessions are evictable: the flood cycles through them.
            s.register(
                &format!("sq{i}"),
                Some(squatter),
                format!("t{i}"),
                caps(4, 8),
            )
            .unwrap();
        }
        assert!(s.get_mut("h").is_some(), "the active session survived");
        assert_eq!(s.len(), 4);
        // When every session is active, a Register is refused rather than evicting one.
        let mut full = Sessions::default();
        for i in 0..3 {
            full.register(&format!("a{i}"), None, format!("t{i}"), caps(3, 8))
                .unwrap();
            full.get_mut(&format!("t{i}")).unwrap().last_active = Some(Instant::now());
        }
        assert_eq!(
            full.register("late", None, "x".into(), caps(3, 8)),
            Err(RegisterRefusal::Full { cap: 3 })
        );
        // Re-registering an actor replaces its own session, full or not.
        assert_eq!(
            full.register("a1", None, "t9".into(), caps(3, 8)),
            Ok((true, 0))
        );
    }

    #[test]
    fn one_peer_gets_its_share_and_records_outlive_sessions() {
        let mut s = Sessions::default();
        let p: IpAddr = "10.0.0.3".parse().unwrap();
        for i in 0..2 {
            s.register(&format!("a{i}"), Some(p), format!("t{i}"), caps(100, 2))
                .unwrap();
        }
        // At its share, the address's least recently seen inactive session makes room ...
        assert_eq!(
            s.register("a2", Some(p), "t2".into(), caps(100, 2)),
            Ok((false, 1))
        );
        assert!(s.get_mut("t0").is_none() && s.get_mut("t1").is_some());
        // ... and when all of its sessions are active, it is refused.
        for t in ["t1", "t2"] {
            s.get_mut(t).unwrap().last_active = Some(Instant::now());
        }
        assert_eq!(
            s.register("a3", Some(p), "t3".into(), caps(100, 2)),
            Err(RegisterRefusal::PeerFull { cap: 2 })
        );
        // Another address is not affected.
        let q: IpAddr = "10.0.0.4".parse().unwrap();
        s.register("b0", Some(q), "u0".into(), caps(100, 2))
            .unwrap();
        assert_eq!(s.strike("t1", 100).unwrap().1, 1);
        s.register("a1", Some(p), "t5".into(), caps(100, 2))
            .unwrap();
        assert_eq!(s.record("a1").strikes, 1, "strikes survive re-registering");
        s.cool_down("t5", Duration::from_secs(60), 100).unwrap();
        assert!(s.get_mut("t5").is_none());
        assert!(matches!(
            s.register("a1", Some(p), "t6".into(), caps(100, 2)),
            Err(RegisterRefusal::CoolingDown { .. })
        ));
    }
}
