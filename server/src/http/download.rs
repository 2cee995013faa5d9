//! Downloads written as the client reads them: a response body fed through a small bounded
//! channel by a producer on the blocking pool, so an archive of any size is never held whole,
//! and the heavy turn that pays for making it is held until the body is done.
//!
//! A client that takes nothing for [`STALL`] loses its download (the connection is cut, never a
//! truncated archive that looks whole), so a reader that stops cannot hold a turn for long.

use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::body::{Body, Bytes};
use tokio::sync::{OwnedSemaphorePermit, mpsc};

/// Bytes handed to the body at a time.
pub const CHUNK: usize = 64 * 1024;
/// Chunks waiting for the client at most (so a download holds at most this × [`CHUNK`]).
pub const QUEUED_CHUNKS: usize = 8;
/// How long a producer waits for the client to take a chunk before giving up.
pub const STALL: Duration = Duration::from_secs(10);

type Chunk = Result<Bytes, io::Error>;

/// A body that yields `bytes` and holds `turn` until it is dropped (sent in full, or the client
/// gone).
pub fn held(bytes: Vec<u8>, turn: OwnedSemaphorePermit) -> Body {
    let stream = futures_util::stream::unfold((Some(bytes), turn), |(bytes, turn)| async move {
        bytes.map(|bytes| (Ok::<_, io::Error>(Bytes::from(bytes)), (None, turn)))
    });
    Body::from_stream(stream)
}

/// A writer on the blocking pool whose bytes become a response body (see [`channel`]).
pub struct ChannelWriter {
    sender: mpsc::Sender<Chunk>,
    buffer: Vec<u8>,
    runtime: tokio::runtime::Handle,
    finished: Arc<AtomicBool>,
    stall: Duration,
}

/// A writer for a producer on the blocking pool and the body it feeds, which holds `turn`.
/// The body ends cleanly only after [`ChannelWriter::finish`]: a producer that fails or
/// panics before it ends the body with an error, so the client sees a cut connection, never a
/// short file that looks whole.
pub fn channel(turn: OwnedSemaphorePermit) -> (ChannelWriter, Body) {
    channel_with(turn, STALL)
}

fn channel_with(turn: OwnedSemaphorePermit, stall: Duration) -> (ChannelWriter, Body) {
    let (sender, receiver) = mpsc::channel::<Chunk>(QUEUED_CHUNKS);
    let finished = Arc::new(AtomicBool::new(false));
    let done = finished.clone();
    let stream = futures_util::stream::unfold(
        (Some(receiver), turn, done),
        |(receiver, turn, done)| async move {
            let mut receiver = receiver?;
            match receiver.recv().await {
                Some(chunk) => Some((chunk, (Some(receiver), turn, done))),
                None if done.load(Ordering::Acquire) => None,
                None => Some((
                    Err(io::Error::other("the download stopped before its end")),
                    (None, turn, done),
                )),
            }
        },
    );
    let writer = ChannelWriter {
        sender,
        buffer: Vec::with_capacity(CHUNK),
        runtime: tokio::runtime::Handle::current(),
        finished,
        stall,
    };
    (writer, Body::from_stream(stream))
}

impl ChannelWriter {
    fn send(&mut self, chunk: Chunk) -> io::Result<()> {
        let sender = self.sender.clone();
        match self.runtime.block_on(tokio::time::timeout(self.stall, sender.send(chunk))) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) => Err(io::Error::new(io::ErrorKind::BrokenPipe, "the client went away")),
            Err(_) => Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!("the client took nothing for {:.1} s", self.stall.as_secs_f64()),
            )),
        }
    }

    fn send_buffer(&mut self) -> io::Result<()> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buffer, Vec::with_capacity(CHUNK));
        self.send(Ok(Bytes::from(chunk)))
    }

    /// Send what is left and end the body cleanly.
    pub fn finish(mut self) -> io::Result<()> {
        self.send_buffer()?;
        self.finished.store(true, Ordering::Release);
        Ok(())
    }
}

impl io::Write for ChannelWriter {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        let room = CHUNK - self.buffer.len();
        let taken = bytes.len().min(room);
        self.buffer.extend_from_slice(&bytes[..taken]);
        if self.buffer.len() == CHUNK {
            self.send_buffer()?;
        }
        Ok(taken)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.send_buffer()
    }
}

#[cfg(test)]
mod tests {
    use std::io::Write as _;

    use tokio::sync::Semaphore;

    use super::*;

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap()
    }

    #[test]
    fn a_reader_that_stops_loses_its_download_and_frees_its_turn() {
        runtime().block_on(async {
            let turns = Arc::new(Semaphore::new(1));
            let turn = turns.clone().acquire_owned().await.unwrap();
            let (mut writer, body) = channel_with(turn, Duration::from_millis(100));
            // Nobody reads: the channel fills (QUEUED_CHUNKS), then the producer gives up.
            let written = tokio::task::spawn_blocking(move || {
                let chunk = vec![7u8; CHUNK];
                for _ in 0..QUEUED_CHUNKS + 4 {
                    writer.write_all(&chunk)?;
                }
                Ok::<_, io::Error>(())
            })
            .await
            .unwrap();
            assert_eq!(written.unwrap_err().kind(), io::ErrorKind::TimedOut);
            assert_eq!(turns.available_permits(), 0, "the body holds the turn");
            drop(body);
            assert_eq!(turns.available_permits(), 1, "a dropped body frees it");
        });
    }

    #[test]
    fn a_finished_download_ends_cleanly_and_an_unfinished_one_in_an_error() {
        runtime().block_on(async {
            let turns = Arc::new(Semaphore::new(2));
            let (mut writer, body) = channel(turns.clone().acquire_owned().await.unwrap());
            tokio::task::spawn_blocking(move || {
                writer.write_all(&vec![1u8; CHUNK + 10]).unwrap();
                writer.finish().unwrap();
            });
            let bytes = axum::body::to_bytes(body, usize::MAX).await.unwrap();
            assert_eq!(bytes.len(), CHUNK + 10);
            let (mut writer, body) = channel(turns.clone().acquire_owned().await.unwrap());
            tokio::task::spawn_blocking(move || {
                writer.write_all(&vec![1u8; CHUNK + 10]).unwrap();
                // Dropped without finish: a failure part way.
            });
            assert!(axum::body::to_bytes(body, usize::MAX).await.is_err(), "a cut body");
            let body = held(vec![3; 5], turns.clone().acquire_owned().await.unwrap());
            assert_eq!(turns.available_permits(), 1);
            assert_eq!(axum::body::to_bytes(body, usize::MAX).await.unwrap().len(), 5);
            assert_eq!(turns.available_permits(), 2);
        });
    }
}
