//! Per-client rate limits on the expensive requests (uploads, launches, comparisons,
//! evaluation requests): a token bucket per client address that holds a minute's allowance
//! and refills evenly. A client over its allowance gets 429 with `Retry-After`; other clients
//! are not slowed. The table of buckets is bounded: when it is full, buckets that have
//! refilled (their clients idle for a minute) are dropped, and if none has, the fullest half.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Most client addresses tracked at once.
const MAX_CLIENTS: usize = 10_000;

/// Buckets by client address.
#[derive(Debug)]
pub struct ClientRate {
    per_minute: u32,
    buckets: Mutex<HashMap<IpAddr, (f64, Instant)>>,
}

impl ClientRate {
    /// `per_minute` requests a minute per client; 0 for no limit.
    pub fn new(per_minute: u32) -> ClientRate {
        ClientRate { per_minute, buckets: Mutex::new(HashMap::new()) }
    }

    /// Take one request from `client`'s allowance: `Ok`, or how long until one is free.
    pub fn take(&self, client: IpAddr) -> Result<(), Duration> {
        self.take_at(client, Instant::now())
    }

    /// Take `count` more from `client`'s allowance (a request that starts that much more
    /// work: a comparison, per experiment), all or none: `Ok`, or how long until that many
    /// are free (`None` when the allowance can never hold that many).
    pub fn take_many(&self, client: IpAddr, count: u32) -> Result<(), Option<Duration>> {
        self.take_many_at(client, count, Instant::now())
    }

    fn take_at(&self, client: IpAddr, now: Instant) -> Result<(), Duration> {
        self.take_many_at(client, 1, now).map_err(|wait| wait.unwrap_or(Duration::MAX))
    }

    fn take_many_at(
        &self,
        client: IpAddr,
        count: u32,
        now: Instant,
    ) -> Result<(), Option<Duration>> {
        if self.per_minute == 0 {
            return Ok(());
        }
        let capacity = f64::from(self.per_minute);
        let per_second = capacity / 60.0;
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        if buckets.len() >= MAX_CLIENTS && !buckets.contains_key(&client) {
            let full = |(tokens, at): &(f64, Instant)| {
                tokens + now.saturating_duration_since(*at).as_secs_f64() * per_second >= capacity
            };
            buckets.retain(|_, bucket| !full(bucket));
            if buckets.len() >= MAX_CLIENTS {
                let mut levels: Vec<f64> = buckets.values().map(|(tokens, _)| *tokens).collect();
                levels.sort_by(f64::total_cmp);
                let median = levels[levels.len() / 2];
                buckets.retain(|_, (tokens, _)| *tokens < median);
            }
        }
        let wanted = f64::from(count);
        if wanted > capacity {
            return Err(None);
        }
        let (tokens, at) = buckets.entry(client).or_insert((capacity, now));
        let refilled =
            (*tokens + now.saturating_duration_since(*at).as_secs_f64() * per_second).min(capacity);
        *at = now;
        if refilled >= wanted {
            *tokens = refilled - wanted;
            Ok(())
        } else {
            *tokens = refilled;
            Err(Some(Duration::from_secs_f64((wanted - refilled) / per_second)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_gets_its_minute_at_once_then_one_request_per_refill() {
        let rate = ClientRate::new(60);
        let (alice, bob): (IpAddr, IpAddr) = ([10, 0, 0, 1].into(), [10, 0, 0, 2].into());
        let start = Instant::now();
        for _ in 0..60 {
            assert!(rate.take_at(alice, start).is_ok());
        }
        let wait = rate.take_at(alice, start).expect_err("the 61st request in a minute");
        assert!((wait.as_secs_f64() - 1.0).abs() < 1e-6, "{wait:?}");
        // Another client is not affected.
        assert!(rate.take_at(bob, start).is_ok());
        // One second refills one request.
        assert!(rate.take_at(alice, start + Duration::from_secs(1)).is_ok());
        assert!(rate.take_at(alice, start + Duration::from_secs(1)).is_err());
    }

    #[test]
    fn a_request_that_starts_many_runs_takes_one_each() {
        let rate = ClientRate::new(60);
        let client: IpAddr = [10, 0, 0, 3].into();
        let start = Instant::now();
        assert!(rate.take_many_at(client, 50, start).is_ok());
        let wait = rate.take_many_at(client, 20, start).expect_err("10 left, 20 asked");
        assert!((wait.unwrap().as_secs_f64() - 10.0).abs() < 1e-6, "{wait:?}");
        assert!(rate.take_many_at(client, 10, start).is_ok(), "all or none: 10 still there");
        assert_eq!(rate.take_many_at(client, 61, start), Err(None), "more than a minute holds");
    }

    #[test]
    fn zero_means_no_limit() {
        let rate = ClientRate::new(0);
        let now = Instant::now();
        assert!((0..10_000).all(|_| rate.take_at([10, 0, 0, 1].into(), now).is_ok()));
    }

    #[test]
    fn the_table_of_clients_stays_bounded() {
        let rate = ClientRate::new(10);
        let now = Instant::now();
        for index in 0..(MAX_CLIENTS as u32 * 3) {
            let _ = rate.take_at(IpAddr::from(index.to_be_bytes()), now);
        }
        assert!(rate.buckets.lock().unwrap_or_else(|e| e.into_inner()).len() <= MAX_CLIENTS);
    }
}
