//! Actor sessions: one per actor id, created by `Register`, named by a random token that every
//! chunk carries.
//!
//! Everything a peer can make the learner hold here is bounded: re-registering replaces the
//! actor's old session, at most `max_sessions` live at once (the least recently active one is
//! evicted beyond), and idle ones expire. The per-session high-water mark on chunk ids
//! catches duplicates; strikes count chunks that made an update non-finite.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// One actor's session.
#[derive(Debug)]
pub struct Session {
    /// The actor's own id.
    pub actor_id: String,
    /// Smallest chunk id still acceptable (the high-water mark).
    pub next_chunk: u64,
    /// Last chunk or registration.
    pub last_seen: Instant,
    /// Chunks of this session that made an update non-finite.
    pub strikes: u32,
}

/// Every live session, by token, plus each actor id's current token.
#[derive(Debug, Default)]
pub struct Sessions {
    by_token: HashMap<String, Session>,
    by_actor: HashMap<String, String>,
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

    /// Starts a session for `actor_id` under `token`, replacing the actor's previous one and
    /// making room under `cap` first. Returns whether an old session was replaced and how many
    /// sessions were swept.
    pub fn register(
        &mut self,
        actor_id: &str,
        token: String,
        idle: Duration,
        cap: usize,
    ) -> (bool, u64) {
        let old = self.by_actor.get(actor_id).cloned();
        if let Some(old) = &old {
            self.remove(old);
        }
        let gone = self.sweep(idle, cap);
        self.by_actor.insert(actor_id.to_string(), token.clone());
        self.by_token.insert(
            token,
            Session {
                actor_id: actor_id.to_string(),
                next_chunk: 0,
                last_seen: Instant::now(),
                strikes: 0,
            },
        );
        (old.is_some(), gone)
    }

    fn remove(&mut self, token: &str) {
        if let Some(s) = self.by_token.remove(token)
            && self.by_actor.get(&s.actor_id).is_some_and(|t| t == token)
        {
            self.by_actor.remove(&s.actor_id);
        }
    }

    /// Drops sessions idle for longer than `idle`, then the least recently seen ones until
    /// at most `cap - 1` remain (room for one more). Returns how many went.
    pub fn sweep(&mut self, idle: Duration, cap: usize) -> u64 {
        let now = Instant::now();
        let stale: Vec<String> = self
            .by_token
            .iter()
            .filter(|(_, s)| now.duration_since(s.last_seen) > idle)
            .map(|(t, _)| t.clone())
            .collect();
        let mut gone = stale.len() as u64;
        for t in stale {
            self.remove(&t);
        }
        while self.by_token.len() >= cap.max(1) {
            let Some(oldest) = self
                .by_token
                .iter()
                .min_by_key(|(_, s)| s.last_seen)
                .map(|(t, _)| t.clone())
            else {
                break;
            };
            self.remove(&oldest);
            gone += 1;
        }
        gone
    }

    /// Gives the session a strike; returns the actor id and its strikes so far.
    pub fn strike(&mut self, token: &str) -> Option<(String, u32)> {
        let s = self.by_token.get_mut(token)?;
        s.strikes += 1;
        Some((s.actor_id.clone(), s.strikes))
    }
}
