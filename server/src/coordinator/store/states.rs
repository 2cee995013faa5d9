//! Where the bytes of learner states live when not in the database: a directory with one file
//! per stored state (a whole state or a delta), named by the attempt that produced it and the
//! checksum its row keeps ([`digest`]); its folder [`POLICIES`] keeps iterations' policies the
//! same way. A file is written and flushed to disk before its row
//! is inserted, checked against the digest whenever it is read, and removed once the
//! transaction that deleted its row commits ([`super::Tx::commit`]); files a crash left without
//! a row are swept after a grace period ([`super::Store::sweep_state_files`]).
//!
//! The default beside an SQLite database (`abs.db` keeps its states in `abs.db-states/`); on
//! Postgres the states stay in the database unless `--state-dir` names a directory, which every
//! replica must share (several hosts: a shared file system).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::{Context, Result, bail};

/// The folder of the learner-state directory that keeps iterations' policies, named the same
/// way (by the attempt that trained one and its checksum).
pub const POLICIES: &str = "policies";

/// How long a file without a row is kept before the sweep removes it: longer than any write
/// takes to reach its row.
pub const SWEEP_GRACE: Duration = Duration::from_secs(600);

/// A directory of learner states.
#[derive(Debug)]
pub struct StateDir {
    root: PathBuf,
}

/// The checksum of `bytes` a file is named by and checked against: XXH3's 128 bits, in hex.
/// It guards against damage (a torn write, a bad disk), not against someone who can write the
/// directory, who could as well write the database; at some 10 GB/s it costs a completion
/// well under a millisecond, where SHA-256 cost the coordinator 5 ms a job.
pub fn digest(bytes: &[u8]) -> String {
    format!("{:032x}", xxhash_rust::xxh3::xxh3_128(bytes))
}

/// The file of `attempt`'s state of digest `digest`: the coordinator's attempt ids are UUIDs,
/// digests hex.
fn file_name(attempt: &str, digest: &str) -> Result<String> {
    let fits = |text: &str, length: usize| {
        !text.is_empty()
            && text.len() <= length
            && text.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
    };
    if !fits(attempt, 64) || !fits(digest, 64) {
        bail!("attempt {attempt:?} and digest {digest:?} cannot name a learner-state file");
    }
    Ok(format!("{attempt}.{digest}"))
}

impl StateDir {
    /// The directory at `root`, created if missing.
    pub fn open(root: &Path) -> Result<StateDir> {
        std::fs::create_dir_all(root).with_context(|| {
            format!("cannot create the learner-state directory {}", root.display())
        })?;
        Ok(StateDir { root: root.to_path_buf() })
    }

    /// Where it is.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Write `bytes` as a state of `attempt`, durably (flushed, renamed into place, the
    /// directory flushed); returns their digest, which names the file with the attempt.
    pub fn write(&self, attempt: &str, bytes: &[u8]) -> Result<String> {
        let digest = digest(bytes);
        let path = self.root.join(file_name(attempt, &digest)?);
        let partial = path.with_extension("partial");
        let write = || -> std::io::Result<()> {
            let mut file = std::fs::File::create(&partial)?;
            file.write_all(bytes)?;
            file.sync_data()?;
            std::fs::rename(&partial, &path)?;
            std::fs::File::open(&self.root)?.sync_all()
        };
        write().with_context(|| format!("cannot write the learner state {}", path.display()))?;
        Ok(digest)
    }

    /// Whether the file of `attempt`'s state of digest `digest` is in place (written whole:
    /// a file gets its name only once flushed).
    pub fn holds(&self, attempt: &str, digest: &str) -> bool {
        file_name(attempt, digest).is_ok_and(|name| self.root.join(name).is_file())
    }

    /// The state of `attempt` whose digest is `digest` (its row's), checked against it.
    pub fn read(&self, attempt: &str, digest: &str) -> Result<Vec<u8>> {
        let path = self.root.join(file_name(attempt, digest)?);
        let bytes = std::fs::read(&path).with_context(|| {
            format!("the learner state of attempt {attempt} is missing: {}", path.display())
        })?;
        let found = self::digest(&bytes);
        if found != digest {
            bail!(
                "the learner state of attempt {attempt} is damaged: {} has digest {found}",
                path.display()
            );
        }
        Ok(bytes)
    }

    /// Remove the files of `states` (attempt, digest) whose rows are gone; one already gone is
    /// no error.
    pub fn remove(&self, states: &[(String, String)]) {
        for (attempt, digest) in states {
            let Ok(name) = file_name(attempt, digest) else { continue };
            let path = self.root.join(name);
            for path in [path.with_extension("partial"), path] {
                match std::fs::remove_file(&path) {
                    Ok(()) => {}
                    Err(error) if error.kind() == std::io::ErrorKind::NotFound => {}
                    Err(error) => {
                        tracing::warn!(path = %path.display(), %error, "cannot remove a learner state");
                    }
                }
            }
        }
    }

    /// The (attempt, digest) of every file older than `grace`, finished or not, for the sweep
    /// to ask the database about.
    pub fn older_than(&self, grace: Duration) -> Result<Vec<(String, String)>> {
        let now = SystemTime::now();
        let mut found = Vec::new();
        for entry in std::fs::read_dir(&self.root)? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let name = name.strip_suffix(".partial").unwrap_or(&name);
            let Some((attempt, digest)) = name.split_once('.') else { continue };
            let modified = entry.metadata().and_then(|m| m.modified()).unwrap_or(now);
            if now.duration_since(modified).unwrap_or_default() >= grace {
                found.push((attempt.to_owned(), digest.to_owned()));
            }
        }
        Ok(found)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_state_reads_back_only_as_written() {
        let root = std::env::temp_dir().join(format!("abs-states-{}", uuid::Uuid::new_v4()));
        let states = StateDir::open(&root).unwrap();
        let attempt = uuid::Uuid::new_v4().to_string();
        let digest = states.write(&attempt, b"the bytes").unwrap();
        assert_eq!(states.read(&attempt, &digest).unwrap(), b"the bytes");
        std::fs::write(root.join(format!("{attempt}.{digest}")), b"the bytez").unwrap();
        let damaged = states.read(&attempt, &digest).unwrap_err().to_string();
        assert!(damaged.contains("is damaged"), "{damaged}");
        assert!(states.write("../escape", b"x").is_err(), "a name that is no attempt id");
        assert_eq!(
            states.older_than(Duration::ZERO).unwrap(),
            vec![(attempt.clone(), digest.clone())]
        );
        assert!(states.older_than(Duration::from_secs(3600)).unwrap().is_empty());
        states.remove(&[(attempt.clone(), digest.clone())]);
        let missing = states.read(&attempt, &digest).unwrap_err().to_string();
        assert!(missing.contains("is missing"), "{missing}");
        states.remove(&[(attempt, digest)]);
        std::fs::remove_dir_all(root).unwrap();
    }
}
