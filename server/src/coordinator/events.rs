//! Event fan-out and claim wake-ups. Events are rows written in the transition's transaction;
//! after it commits they go to this coordinator's subscribers at once and, on Postgres, to
//! every other replica's through `pg_notify` (delivered at commit, carrying the events or, when
//! too large, their ids). Each replica's listener publishes what others made, catches up from
//! the events table after a lost connection, and wakes its waiting claimers when another
//! replica queued a job of their kind.

use std::collections::{HashSet, VecDeque};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use tokio::sync::{Notify, broadcast, watch};

/// A progress event, as stored and as streamed.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Event {
    /// Increasing id (the SSE id). Ids are unique; within one experiment they follow commit
    /// order, since every transition of an experiment holds its lock.
    pub id: i64,
    /// The experiment it concerns.
    pub experiment_id: Option<i64>,
    /// Kind: created, running, iteration, selected, evaluated, succeeded, failed, cancelled,
    /// retry.
    pub kind: String,
    /// Details.
    pub data: serde_json::Value,
}

/// The job kinds claimers wait for.
pub const JOB_KINDS: [&str; 3] = ["train_iteration", "evaluate", "clone_behaviour"];

/// Index of a job kind in [`JOB_KINDS`].
pub fn kind_index(kind: &str) -> Option<usize> {
    JOB_KINDS.iter().position(|k| *k == kind)
}

/// What a transition announces once it commits: its events and the jobs it made ready.
#[derive(Debug, Default)]
pub struct Pending {
    /// Events, in the order they were written.
    pub events: Vec<Event>,
    /// Jobs made ready, per kind of [`JOB_KINDS`].
    pub ready: [u32; JOB_KINDS.len()],
}

impl Pending {
    /// Note a job of `kind` made ready.
    pub fn job_ready(&mut self, kind: &str) {
        if let Some(index) = kind_index(kind) {
            self.ready[index] += 1;
        }
    }
}

/// A notification as sent between replicas.
#[derive(Debug, Serialize, Deserialize)]
pub struct Notice {
    /// The replica that sent it.
    #[serde(rename = "o")]
    pub origin: String,
    /// The events themselves, when they fit.
    #[serde(rename = "e", default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<Event>,
    /// Ids of events too large to carry.
    #[serde(rename = "i", default, skip_serializing_if = "Vec::is_empty")]
    pub ids: Vec<i64>,
    /// Jobs made ready per kind.
    #[serde(rename = "r", default)]
    pub ready: [u32; JOB_KINDS.len()],
}

/// Largest notification payload sent (Postgres refuses 8,000 bytes and more).
pub const MAX_NOTICE_BYTES: usize = 7_000;

/// Ids published recently, to drop the second copy of an event that arrives both from this
/// replica's commit and from a catch-up read.
#[derive(Debug, Default)]
struct Seen {
    order: VecDeque<i64>,
    set: HashSet<i64>,
}

const SEEN_CAPACITY: usize = 16_384;

impl Seen {
    fn insert(&mut self, id: i64) -> bool {
        if !self.set.insert(id) {
            return false;
        }
        self.order.push_back(id);
        if self.order.len() > SEEN_CAPACITY
            && let Some(oldest) = self.order.pop_front()
        {
            self.set.remove(&oldest);
        }
        true
    }
}

/// This coordinator's side of the fan-out.
pub struct Fanout {
    /// This replica's id in notifications.
    pub origin: String,
    sender: broadcast::Sender<Event>,
    seen: Mutex<Seen>,
    /// Postgres: the position (transaction, id) up to which every stored event is settled and
    /// has been published here; `None` until the listener's first catch-up.
    settled: Mutex<Option<(i64, i64)>>,
    ready: [Notify; JOB_KINDS.len()],
    closing: watch::Sender<bool>,
}

impl Default for Fanout {
    fn default() -> Self {
        Fanout::new()
    }
}

impl Fanout {
    /// A fan-out with a fresh replica id.
    pub fn new() -> Fanout {
        let (sender, _) = broadcast::channel(4096);
        Fanout {
            origin: uuid::Uuid::new_v4().simple().to_string(),
            sender,
            seen: Mutex::new(Seen::default()),
            settled: Mutex::new(None),
            ready: std::array::from_fn(|_| Notify::new()),
            closing: watch::Sender::new(false),
        }
    }

    /// Live events.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.sender.subscribe()
    }

    /// Hand events to the subscribers, each once.
    pub fn publish(&self, events: impl IntoIterator<Item = Event>) {
        let mut seen = self.seen.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        for event in events {
            if seen.insert(event.id) {
                let _ = self.sender.send(event);
            }
        }
    }

    /// The position up to which every event is settled and published here (Postgres).
    pub fn settled(&self) -> Option<(i64, i64)> {
        *self.settled.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Move the settled position on (never back).
    pub fn settle(&self, position: (i64, i64)) {
        let mut settled = self.settled.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if settled.is_none_or(|current| position > current) {
            *settled = Some(position);
        }
    }

    /// Wake one waiting claimer per job made ready, of the job's kind only.
    pub fn wake(&self, ready: &[u32; JOB_KINDS.len()]) {
        for (notify, count) in self.ready.iter().zip(ready) {
            for _ in 0..*count {
                notify.notify_one();
            }
        }
    }

    /// Wake every waiting claimer (after a lost notification connection).
    pub fn wake_all(&self) {
        for notify in &self.ready {
            notify.notify_waiters();
        }
    }

    /// The wake-up of claimers of kind `index`.
    pub fn ready(&self, index: usize) -> &Notify {
        &self.ready[index]
    }

    /// Tell long-lived streams that the coordinator is shutting down.
    pub fn close(&self) {
        self.closing.send_replace(true);
    }

    /// Resolves once [`Fanout::close`] has been called.
    pub fn closed(&self) -> impl Future<Output = ()> + Send + use<> {
        let mut closing = self.closing.subscribe();
        async move {
            let _ = closing.wait_for(|closed| *closed).await;
        }
    }

    /// The notification payloads announcing `pending`: the events when they fit in one, else
    /// their ids, in as many payloads as they take (each within [`MAX_NOTICE_BYTES`]; the first
    /// carries the jobs made ready). None when there is nothing to announce.
    pub fn notices(&self, pending: &Pending) -> Vec<String> {
        if pending.events.is_empty() && pending.ready.iter().all(|count| *count == 0) {
            return Vec::new();
        }
        let whole = Notice {
            origin: self.origin.clone(),
            events: pending.events.clone(),
            ids: Vec::new(),
            ready: pending.ready,
        };
        match serde_json::to_string(&whole) {
            Ok(text) if text.len() <= MAX_NOTICE_BYTES => return vec![text],
            _ => {}
        }
        // An id takes at most 20 digits and a comma; the rest of a notice well under 200 bytes.
        let per_notice = (MAX_NOTICE_BYTES - 200) / 21;
        let ids: Vec<i64> = pending.events.iter().map(|event| event.id).collect();
        ids.chunks(per_notice)
            .enumerate()
            .filter_map(|(index, chunk)| {
                serde_json::to_string(&Notice {
                    origin: self.origin.clone(),
                    events: Vec::new(),
                    ids: chunk.to_vec(),
                    ready: if index == 0 { pending.ready } else { [0; JOB_KINDS.len()] },
                })
                .ok()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(id: i64) -> Event {
        Event { id, experiment_id: Some(1), kind: "iteration".into(), data: serde_json::json!({}) }
    }

    #[test]
    fn an_event_is_published_once_however_often_it_arrives() {
        let fanout = Fanout::new();
        let mut receiver = fanout.subscribe();
        fanout.publish([event(2), event(1)]);
        fanout.publish([event(1), event(3)]);
        let ids: Vec<i64> = std::iter::from_fn(|| receiver.try_recv().ok()).map(|e| e.id).collect();
        assert_eq!(ids, vec![2, 1, 3]);
    }

    /// A job made ready wakes one claimer of its kind, and none of the others.
    #[tokio::test]
    async fn a_ready_job_wakes_one_claimer_of_its_kind_only() {
        use std::future::Future;
        use std::task::{Context, Waker};
        let fanout = Fanout::new();
        let mut training = Box::pin(fanout.ready(0).notified());
        let mut evaluating = Box::pin(fanout.ready(1).notified());
        let mut evaluating_too = Box::pin(fanout.ready(1).notified());
        for waiting in [&mut training, &mut evaluating, &mut evaluating_too] {
            waiting.as_mut().enable();
        }
        fanout.wake(&[0, 1, 0]);
        let mut context = Context::from_waker(Waker::noop());
        let woken =
            |future: &mut std::pin::Pin<Box<tokio::sync::futures::Notified<'_>>>,
             context: &mut Context<'_>| { future.as_mut().poll(context).is_ready() };
        assert!(!woken(&mut training, &mut context), "another kind's claimer sleeps on");
        let evaluators =
            [woken(&mut evaluating, &mut context), woken(&mut evaluating_too, &mut context)];
        assert_eq!(evaluators.iter().filter(|w| **w).count(), 1, "one claimer per job");
    }

    #[test]
    fn a_large_notice_names_its_events_instead_of_carrying_them() {
        let fanout = Fanout::new();
        let mut pending = Pending::default();
        pending.events.push(event(5));
        pending.job_ready("evaluate");
        let small: Notice = serde_json::from_str(&fanout.notices(&pending)[0]).unwrap();
        assert_eq!(small.events, vec![event(5)]);
        assert_eq!(small.ready, [0, 1, 0]);
        pending.events[0].data = serde_json::json!({"text": "x".repeat(MAX_NOTICE_BYTES)});
        let texts = fanout.notices(&pending);
        assert_eq!(texts.len(), 1);
        assert!(texts[0].len() <= MAX_NOTICE_BYTES);
        let large: Notice = serde_json::from_str(&texts[0]).unwrap();
        assert!(large.events.is_empty());
        assert_eq!(large.ids, vec![5]);
        assert!(fanout.notices(&Pending::default()).is_empty());
    }

    /// A transition with thousands of events (a comparison of a thousand experiments) names
    /// them in as many notices as they take, each within the size Postgres accepts.
    #[test]
    fn thousands_of_events_are_named_in_notices_that_each_fit() {
        let fanout = Fanout::new();
        let mut pending = Pending {
            events: (0..5_000).map(|id| event(i64::MAX - id)).collect(),
            ..Pending::default()
        };
        pending.job_ready("train_iteration");
        let texts = fanout.notices(&pending);
        assert!(texts.len() > 1);
        let mut named = Vec::new();
        for (index, text) in texts.iter().enumerate() {
            assert!(text.len() <= MAX_NOTICE_BYTES, "{} bytes", text.len());
            let notice: Notice = serde_json::from_str(text).unwrap();
            assert_eq!(notice.ready, if index == 0 { [1, 0, 0] } else { [0, 0, 0] });
            named.extend(notice.ids);
        }
        assert_eq!(named, pending.events.iter().map(|e| e.id).collect::<Vec<_>>());
    }
}
