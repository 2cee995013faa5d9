//! The one-coordinator rule of SQLite: a coordinator holds an exclusive lock on a file beside
//! the database for as long as it runs, taken before it opens the database, so a second
//! process on the same file is refused before it changes anything.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::PathBuf;

use anyhow::{Context, Result, bail};

/// The held lock; dropped (or the process gone), it is free again.
#[derive(Debug)]
pub struct FileLock {
    _file: File,
}

/// The database file a `sqlite://` URL names, or `None` for an in-memory database.
pub fn database_path(url: &str) -> Option<PathBuf> {
    let rest = url.strip_prefix("sqlite://").or_else(|| url.strip_prefix("sqlite:"))?;
    let path = rest.split('?').next().unwrap_or(rest);
    if path.is_empty() || path == ":memory:" {
        return None;
    }
    Some(PathBuf::from(path))
}

/// Take the coordinator's lock on the database that `url` names (nothing for an in-memory
/// database). Fails at once, with a message that says why, when another process holds it.
pub fn lock_database(url: &str) -> Result<Option<FileLock>> {
    let Some(database) = database_path(url) else { return Ok(None) };
    let mut name = database.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".lock");
    let path = database.with_file_name(name);
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open the lock file {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(Some(FileLock { _file: file })),
        Err(TryLockError::WouldBlock) => bail!(
            "another coordinator is running on the SQLite database {} (it holds {}); SQLite \
             serves one coordinator per database file: stop the other one, or use Postgres \
             (--database-url postgres://...) to run several",
            database.display(),
            path.display()
        ),
        Err(TryLockError::Error(error)) => {
            Err(error).with_context(|| format!("cannot lock {}", path.display()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn database_paths_come_from_the_url() {
        assert_eq!(database_path("sqlite://a/b.db?mode=rwc"), Some(PathBuf::from("a/b.db")));
        assert_eq!(database_path("sqlite:///tmp/x.db"), Some(PathBuf::from("/tmp/x.db")));
        assert_eq!(database_path("sqlite::memory:"), None);
    }

    #[test]
    fn a_second_lock_on_the_same_database_is_refused() {
        let directory = std::env::temp_dir().join(format!("abs-lock-{}", std::process::id()));
        let url = format!("sqlite://{}", directory.join("abs.db").display());
        let first = lock_database(&url).unwrap_or_else(|e| panic!("{e:#}"));
        let second = lock_database(&url);
        let message = format!("{:#}", second.err().map(|e| e.to_string()).unwrap_or_default());
        assert!(message.contains("another coordinator"), "{message}");
        drop(first);
        assert!(lock_database(&url).is_ok(), "the lock is free once its holder is gone");
        let _ = std::fs::remove_dir_all(&directory);
    }
}
