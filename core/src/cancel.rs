//! Cooperative cancellation for long computations: a shared flag that training, Monte-Carlo
//! rollouts and behavioural cloning check at least once per episode, rollout or epoch, so a
//! worker can stop a cancelled or fenced job within one episode instead of abandoning a busy
//! thread.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A cancellation flag: cloned handles share it; [`Cancel::never`] is never set.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Option<Arc<AtomicBool>>);

/// The computation was cancelled before it finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("cancelled")]
pub struct Cancelled;

impl Cancel {
    /// A flag that can be set with [`Cancel::cancel`].
    pub fn new() -> Cancel {
        Cancel(Some(Arc::new(AtomicBool::new(false))))
    }

    /// A flag that is never set (for computations nobody stops).
    pub fn never() -> Cancel {
        Cancel(None)
    }

    /// Ask every holder of this flag to stop.
    pub fn cancel(&self) {
        if let Some(flag) = &self.0 {
            flag.store(true, Ordering::Release);
        }
    }

    /// Whether stopping was asked for.
    pub fn is_cancelled(&self) -> bool {
        self.0.as_ref().is_some_and(|flag| flag.load(Ordering::Acquire))
    }

    /// `Err(Cancelled)` once stopping was asked for: the check the loops make.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.is_cancelled() { Err(Cancelled) } else { Ok(()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_and_never_stays_clear() {
        let flag = Cancel::new();
        let handle = flag.clone();
        assert_eq!(handle.check(), Ok(()));
        flag.cancel();
        assert_eq!(handle.check(), Err(Cancelled));
        let never = Cancel::never();
        never.cancel();
        assert!(!never.is_cancelled());
    }
}
