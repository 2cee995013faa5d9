//! Postgres's LISTEN side: one connection per coordinator that hears every replica's
//! `pg_notify`s (events, and jobs made ready), reconnecting by itself. A lost connection is
//! reported, since notifications sent while it was down are gone and the caller must catch up
//! from the tables.

use anyhow::Result;
use sqlx::postgres::PgListener;

/// The channel every replica notifies and listens on: events, and jobs made ready.
pub const CHANNEL: &str = "abs_control_plane";

/// What the listener heard.
#[derive(Debug)]
pub enum Heard {
    /// A notification on one of the channels.
    Notification {
        /// Its payload.
        payload: String,
    },
    /// The connection was lost (and is being re-established): notifications may be missed.
    Lost,
}

/// A listening connection.
pub struct Listener {
    inner: PgListener,
}

impl Listener {
    /// Connect to `url` and listen on the control plane's channel.
    pub async fn connect(url: &str) -> Result<Listener> {
        let mut inner = PgListener::connect(url).await?;
        inner.listen(CHANNEL).await?;
        Ok(Listener { inner })
    }

    /// The next notification, or word that the connection was lost. An error means the
    /// database cannot be reached now; calling again retries.
    pub async fn next(&mut self) -> Result<Heard> {
        match self.inner.try_recv().await {
            Ok(Some(notification)) => {
                Ok(Heard::Notification { payload: notification.payload().to_owned() })
            }
            Ok(None) => Ok(Heard::Lost),
            Err(error) => Err(error.into()),
        }
    }
}

/// Create an empty database `name` on the server of `url` (a benchmark's scratch database);
/// returns its URL.
pub async fn create_database(url: &str, name: &str) -> Result<String> {
    use sqlx::Connection;
    anyhow::ensure!(
        name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
        "database name {name:?}: letters, digits and _ only"
    );
    let mut connection = sqlx::PgConnection::connect(url).await?;
    sqlx::raw_sql(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
        .execute(&mut connection)
        .await?;
    sqlx::raw_sql(&format!("CREATE DATABASE {name}")).execute(&mut connection).await?;
    connection.close().await?;
    let base = url.rsplit_once('/').map_or(url, |(base, _)| base);
    Ok(format!("{base}/{name}"))
}

/// Drop the database `name` on the server of `url`.
pub async fn drop_database(url: &str, name: &str) -> Result<()> {
    use sqlx::Connection;
    let mut connection = sqlx::PgConnection::connect(url).await?;
    sqlx::raw_sql(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
        .execute(&mut connection)
        .await?;
    connection.close().await?;
    Ok(())
}
