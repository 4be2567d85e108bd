//! What an actor may append to the run's `metrics.jsonl` through `metrics/actor/{id}`, pure
//! logic: events of its own id only, each small, at a bounded rate and volume per actor, so
//! that no peer fills the coordinator's disk or speaks for another actor.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// The largest event an actor may send (its `actor_failed` error text included).
pub const MAX_EVENT_BYTES: usize = 16 << 10;
/// Events one actor may send per [`WINDOW`]: an adapter swap per update and the odd failure
/// are a few a minute.
pub const MAX_EVENTS: u32 = 600;
/// Bytes one actor may send per [`WINDOW`].
pub const MAX_BYTES: usize = 1 << 20;
/// The window the limits count over.
pub const WINDOW: Duration = Duration::from_secs(60);
/// Events and bytes of all actors together per [`WINDOW`]: ids that change with every
/// message share this budget.
pub const MAX_TOTAL_EVENTS: u32 = 20_000;
/// See [`MAX_TOTAL_EVENTS`].
pub const MAX_TOTAL_BYTES: usize = 32 << 20;
/// Actors whose windows are kept; beyond it the oldest window is forgotten, so that forged
/// ids cannot grow the table.
pub const MAX_ACTORS: usize = 4096;

/// One budget's count in the current window.
struct Window {
    start: Instant,
    events: u32,
    bytes: usize,
}

impl Window {
    /// An empty window starting at `now`.
    fn new(now: Instant) -> Self {
        Window { start: now, events: 0, bytes: 0 }
    }

    /// The window current at `now`: this one, or a fresh one once [`WINDOW`] has passed.
    fn at(&mut self, now: Instant) -> &mut Self {
        if now.duration_since(self.start) >= WINDOW {
            *self = Window::new(now);
        }
        self
    }

    /// Whether `bytes` more fit under `max_events` and `max_bytes`.
    fn fits(&self, bytes: usize, max_events: u32, max_bytes: usize) -> bool {
        self.events < max_events && self.bytes + bytes <= max_bytes
    }

    /// Counts one event of `bytes`.
    fn take(&mut self, bytes: usize) {
        self.events += 1;
        self.bytes += bytes;
    }
}

/// The per-actor budgets, and what was refused.
#[derive(Default)]
pub struct EventBudget {
    windows: HashMap<String, Window>,
    total: Option<Window>,
    /// Events refused (too large, another actor's id, over the budget, not JSON).
    pub refused: u64,
}

impl EventBudget {
    /// Whether `payload`, heard on `metrics/actor/{sender}` at `now`, may be appended; why
    /// not, otherwise (counted in `refused`).
    pub fn admit(&mut self, sender: &str, payload: &[u8], now: Instant) -> Result<serde_json::Value, String> {
        let r = self.check(sender, payload, now);
        if r.is_err() {
            self.refused += 1;
        }
        r
    }

    fn check(&mut self, sender: &str, payload: &[u8], now: Instant) -> Result<serde_json::Value, String> {
        if payload.len() > MAX_EVENT_BYTES {
            return Err(format!("an event of {} bytes (at most {MAX_EVENT_BYTES})", payload.len()));
        }
        let v: serde_json::Value = serde_json::from_slice(payload).map_err(|e| format!("not JSON: {e}"))?;
        if v["actor"].as_str() != Some(sender) {
            return Err(format!("it speaks for actor {} on {sender}'s key", v["actor"]));
        }
        if !self.windows.contains_key(sender) && self.windows.len() >= MAX_ACTORS {
            let oldest = self.windows.iter().min_by_key(|(_, w)| w.start).map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                self.windows.remove(&k);
            }
        }
        let n = payload.len();
        let w = self.windows.entry(sender.to_string()).or_insert_with(|| Window::new(now)).at(now);
        if !w.fits(n, MAX_EVENTS, MAX_BYTES) {
            return Err(format!("over its budget of {MAX_EVENTS} events or {MAX_BYTES} bytes a minute"));
        }
        let t = self.total.get_or_insert_with(|| Window::new(now)).at(now);
        if !t.fits(n, MAX_TOTAL_EVENTS, MAX_TOTAL_BYTES) {
            return Err(format!(
                "over the actors' joint budget of {MAX_TOTAL_EVENTS} events or {MAX_TOTAL_BYTES} bytes a minute"
            ));
        }
        t.take(n);
        w.take(n);
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(actor: &str, pad: usize) -> Vec<u8> {
        serde_json::json!({"event": "adapter_applied", "actor": actor, "pad": "x".repeat(pad)}).to_string().into_bytes()
    }

    #[test]
    fn an_actor_speaks_only_for_itself_in_small_events() {
        let mut b = EventBudget::default();
        let t = Instant::now();
        assert!(b.admit("a", &event("a", 10), t).is_ok());
        assert!(b.admit("a", &event("b", 10), t).unwrap_err().contains("speaks for"));
        assert!(b.admit("a", &event("a", MAX_EVENT_BYTES), t).unwrap_err().contains("bytes"));
        assert!(b.admit("a", b"not json", t).unwrap_err().contains("JSON"));
        assert_eq!(b.refused, 3);
        // MAX_EVENT_BYTES exactly is allowed, one more byte is not.
        let at_limit = |pad| event("a", pad).len();
        let pad = (0..MAX_EVENT_BYTES).rev().find(|&p| at_limit(p) == MAX_EVENT_BYTES).unwrap();
        assert!(b.admit("a", &event("a", pad), t).is_ok());
        assert!(b.admit("a", &event("a", pad + 1), t).is_err());
    }

    #[test]
    fn a_flood_is_cut_at_the_budget_and_the_next_window_opens_again() {
        let mut b = EventBudget::default();
        let t = Instant::now();
        let admitted = (0..MAX_EVENTS + 50).filter(|_| b.admit("a", &event("a", 10), t).is_ok()).count();
        assert_eq!(admitted, MAX_EVENTS as usize);
        assert!(b.admit("other", &event("other", 10), t).is_ok(), "another actor has its own budget");
        let big = event("a", MAX_EVENT_BYTES - 100);
        let mut fresh = EventBudget::default();
        let fit = (0..200).filter(|_| fresh.admit("a", &big, t).is_ok()).count();
        assert_eq!(fit, MAX_BYTES / big.len(), "bytes bound the volume too");
        assert!(b.admit("a", &event("a", 10), t + WINDOW).is_ok(), "a new window");
    }

    #[test]
    fn forged_ids_do_not_grow_the_table() {
        let mut b = EventBudget::default();
        let t = Instant::now();
        for i in 0..MAX_ACTORS + 100 {
            let id = format!("a{i}");
            assert!(b.admit(&id, &event(&id, 1), t + Duration::from_millis(i as u64)).is_ok());
        }
        assert_eq!(b.windows.len(), MAX_ACTORS);
    }

    #[test]
    fn ids_that_change_with_every_message_share_one_budget() {
        let mut b = EventBudget::default();
        let t = Instant::now();
        let admitted = (0..MAX_TOTAL_EVENTS + 100)
            .filter(|i| {
                let id = format!("x{i}");
                b.admit(&id, &event(&id, 1), t).is_ok()
            })
            .count();
        assert_eq!(admitted, MAX_TOTAL_EVENTS as usize);
    }
}
