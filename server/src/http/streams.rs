//! The slots of Server-Sent Event streams: at most `--max-event-streams` anonymous streams at
//! once, and of those at most `--max-event-streams-per-client` from one client address, so
//! one client cannot take every slot; clients that show the API token (when one is set) have
//! slots of their own, as many again, and are not held back by anonymous ones.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Anonymous streams from one client address at once by default.
pub const DEFAULT_PER_CLIENT: usize = 16;

/// Anonymous streams held, by client address.
type Held = Arc<Mutex<HashMap<IpAddr, usize>>>;

/// Why a stream was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Full {
    /// Every slot of its kind is taken.
    All,
    /// Its client already holds its share.
    Client,
}

/// The slots.
#[derive(Debug)]
pub struct StreamSlots {
    anonymous: Arc<Semaphore>,
    authenticated: Arc<Semaphore>,
    per_client: usize,
    clients: Held,
}

/// A stream's slot, given back when it is dropped (the stream ends).
#[derive(Debug)]
pub struct Slot {
    _permit: OwnedSemaphorePermit,
    client: Option<(IpAddr, Held)>,
}

impl Drop for Slot {
    fn drop(&mut self) {
        if let Some((client, clients)) = &self.client {
            let mut clients = clients.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            if let Some(count) = clients.get_mut(client) {
                *count -= 1;
                if *count == 0 {
                    clients.remove(client);
                }
            }
        }
    }
}

impl StreamSlots {
    /// `total` anonymous streams (and as many authenticated), `per_client` anonymous ones a
    /// client address.
    pub fn new(total: usize, per_client: usize) -> StreamSlots {
        StreamSlots {
            anonymous: Arc::new(Semaphore::new(total)),
            authenticated: Arc::new(Semaphore::new(total)),
            per_client: per_client.max(1),
            clients: Arc::new(Mutex::new(HashMap::new())),
        }
    }

    /// A slot for a stream from `client`, authenticated or not.
    pub fn take(&self, client: Option<IpAddr>, authenticated: bool) -> Result<Slot, Full> {
        if authenticated {
            let permit = self.authenticated.clone().try_acquire_owned().map_err(|_| Full::All)?;
            return Ok(Slot { _permit: permit, client: None });
        }
        let Some(client) = client else {
            let permit = self.anonymous.clone().try_acquire_owned().map_err(|_| Full::All)?;
            return Ok(Slot { _permit: permit, client: None });
        };
        let mut clients = self.clients.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let held = clients.get(&client).copied().unwrap_or(0);
        if held >= self.per_client {
            return Err(Full::Client);
        }
        let permit = self.anonymous.clone().try_acquire_owned().map_err(|_| Full::All)?;
        clients.insert(client, held + 1);
        Ok(Slot { _permit: permit, client: Some((client, self.clients.clone())) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_client_cannot_take_every_slot_and_the_token_has_slots_of_its_own() {
        let slots = StreamSlots::new(4, 2);
        let (alice, bob, carol): (IpAddr, IpAddr, IpAddr) =
            ([10, 0, 0, 1].into(), [10, 0, 0, 2].into(), [10, 0, 0, 3].into());
        let first = slots.take(Some(alice), false).unwrap();
        let _second = slots.take(Some(alice), false).unwrap();
        assert_eq!(slots.take(Some(alice), false).unwrap_err(), Full::Client);
        let _bob = (slots.take(Some(bob), false).unwrap(), slots.take(Some(bob), false).unwrap());
        assert_eq!(slots.take(Some(carol), false).unwrap_err(), Full::All);
        let _trusted = slots.take(Some(carol), true).expect("the token's own slots");
        drop(first);
        let _again = slots.take(Some(alice), false).expect("a closed stream frees its slot");
        assert_eq!(slots.clients.lock().unwrap().len(), 2);
    }
}
