//! The commands that talk to a running coordinator over its REST API: `abs sweep --spec FILE`
//! (launch a sweep, optionally wait and print its grouped table) and `abs export` (an
//! experiment's table or a sweep's grouped table, as CSV or Arrow IPC). Plain HTTP; for a
//! coordinator behind TLS use its API with any HTTPS client.

use std::io::Write as _;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context as _, Result, bail};
use serde_json::Value;

/// Largest answer read (an export of a large experiment's steps fits).
const MAX_ANSWER: u64 = 2 * 1024 * 1024 * 1024;

/// A coordinator's REST API at `base` (http://host:port), with the API token if one is set.
pub struct Client {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

impl Client {
    /// A client of the coordinator at `base`.
    pub fn new(base: &str, token: Option<String>) -> Result<Client> {
        let base = base.trim_end_matches('/').to_owned();
        if base.starts_with("https://") {
            bail!(
                "--coordinator {base}: this command speaks plain HTTP; reach a TLS coordinator's \
                 API with an HTTPS client (curl) instead"
            );
        }
        if !base.starts_with("http://") {
            bail!("--coordinator must be an http:// URL, got {base:?}");
        }
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(600)))
            .build()
            .new_agent();
        Ok(Client { base, token, agent })
    }

    fn answer(
        &self,
        what: &str,
        response: Result<ureq::http::Response<ureq::Body>, ureq::Error>,
    ) -> Result<Vec<u8>> {
        let mut response = response
            .with_context(|| format!("{what}: cannot reach the coordinator at {}", self.base))?;
        let status = response.status().as_u16();
        let body = response.body_mut().with_config().limit(MAX_ANSWER).read_to_vec()?;
        if status >= 400 {
            let problem: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
            let detail = problem["detail"]
                .as_str()
                .map_or_else(|| String::from_utf8_lossy(&body).into_owned(), str::to_owned);
            bail!("{what}: {status} {detail}");
        }
        Ok(body)
    }

    /// `GET path`.
    pub fn get(&self, path: &str) -> Result<Vec<u8>> {
        self.answer(&format!("GET {path}"), self.get_request(path).call())
    }

    fn get_request(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        let mut request = self.agent.get(format!("{}{path}", self.base));
        if let Some(token) = &self.token {
            request = request.header("Authorization", format!("Bearer {token}"));
        }
        request
    }

    /// `GET path`, its body copied into `out` as it arrives (an answer of any size in bounded
    /// memory); a refusal is read whole (a problem document is small) and named. The bytes
    /// copied.
    pub fn get_into(&self, path: &str, out: &mut dyn std::io::Write) -> Result<u64> {
        let what = format!("GET {path}");
        let mut response = self
            .get_request(path)
            .call()
            .with_context(|| format!("{what}: cannot reach the coordinator at {}", self.base))?;
        if response.status().as_u16() >= 400 {
            self.answer(&what, Ok(response))?;
            bail!("{what}: refused");
        }
        let mut reader = response.body_mut().with_config().limit(u64::MAX).reader();
        std::io::copy(&mut reader, out).with_context(|| format!("{what}: reading the answer"))
    }

    /// `POST path` with a JSON body.
    pub fn post_json(&self, path: &str, body: &[u8]) -> Result<Value> {
        let mut request = self
            .agent
            .post(format!("{}{path}", self.base))
            .header("Content-Type", "application/json");
        if let Some(token) = &self.token {
            request = request.header("Authorization", format!("Bearer {token}"));
        }
        let bytes = self.answer(&format!("POST {path}"), request.send(body))?;
        Ok(serde_json::from_slice(&bytes)?)
    }
}

/// `abs sweep --spec FILE`: launch the sweep the file describes (the body of `POST
/// /api/v1/sweeps`, JSON); with `wait`, poll until none of it is pending or running and print
/// its grouped table, one line per grid point and role.
pub fn sweep(client: &Client, spec: &Path, wait: bool) -> Result<()> {
    let bytes = std::fs::read(spec).with_context(|| format!("reading {}", spec.display()))?;
    let _: Value = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: the spec is not JSON", spec.display()))?;
    let launched = client.post_json("/api/v1/sweeps", &bytes)?;
    writeln!(std::io::stdout().lock(), "{launched}")?;
    if !wait {
        return Ok(());
    }
    let id = launched["id"].as_str().context("the coordinator's answer names no sweep")?;
    let view = loop {
        let view: Value = serde_json::from_slice(&client.get(&format!("/api/v1/sweeps/{id}"))?)?;
        let counts = &view["counts"];
        let going =
            counts["pending"].as_u64().unwrap_or(0) + counts["running"].as_u64().unwrap_or(0);
        if going == 0 {
            break view;
        }
        std::thread::sleep(Duration::from_secs(2));
    };
    let mut out = std::io::stdout().lock();
    writeln!(out, "sweep {id}: {}", view["status"].as_str().unwrap_or(""))?;
    for row in view["rows"].as_array().into_iter().flatten() {
        let cell = |key: &str| {
            row[key]["mean"].as_f64().map_or_else(
                || "–".to_owned(),
                |m| format!("{m:.3} ± {:.3}", row[key]["sd"].as_f64().unwrap_or(0.0)),
            )
        };
        writeln!(
            out,
            "point {} {} {} {}: distance ratio {} radius ratio {} in view {} (n = {})",
            row["point"],
            row["values"],
            row["task"].as_str().unwrap_or(""),
            row["role"].as_str().unwrap_or(""),
            cell("distance_ratio"),
            cell("radius_ratio"),
            cell("in_view"),
            row["distance"]["n"],
        )?;
    }
    Ok(())
}

/// `abs export`: an experiment's `table` or a sweep's grouped table as `format` (csv or
/// arrow), written to `output` (standard output without one) as it arrives, so an export of
/// any size takes little memory. A file is written beside its name first and renamed into
/// place only once the whole answer is in: a refusal or a cut connection leaves no partial
/// file under the name asked for (and whatever was there before untouched).
pub fn export(
    client: &Client,
    experiment: Option<&str>,
    sweep: Option<&str>,
    table: &str,
    format: &str,
    output: Option<&Path>,
) -> Result<()> {
    let path = match (experiment, sweep) {
        (Some(id), None) => format!(
            "/api/v1/experiments/{}/export?table={}&format={}",
            word("--experiment", id)?,
            word("--table", table)?,
            word("--format", format)?
        ),
        (None, Some(id)) => format!(
            "/api/v1/sweeps/{}/export?format={}",
            word("--sweep", id)?,
            word("--format", format)?
        ),
        _ => bail!("give --experiment ID or --sweep ID"),
    };
    let Some(file) = output else {
        let mut out = std::io::stdout().lock();
        client.get_into(&path, &mut out)?;
        return Ok(out.flush()?);
    };
    let mut part = file.as_os_str().to_owned();
    part.push(".part");
    let part = std::path::PathBuf::from(part);
    let written = (|| -> Result<()> {
        let mut out = std::io::BufWriter::new(
            std::fs::File::create(&part).with_context(|| format!("writing {}", part.display()))?,
        );
        client.get_into(&path, &mut out)?;
        out.into_inner()
            .map_err(|error| error.into_error())
            .and_then(|file| file.sync_all())
            .with_context(|| format!("writing {}", part.display()))?;
        std::fs::rename(&part, file).with_context(|| format!("writing {}", file.display()))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&part);
    }
    written
}

/// `value` of `flag` as it goes into a URL: ids, table and format names are letters, digits and
/// `-_.`; anything else (a `?` or `&` that would change the request) is refused, naming the flag.
fn word<'a>(flag: &str, value: &'a str) -> Result<&'a str> {
    if value.is_empty()
        || value.len() > 64
        || !value.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
    {
        bail!("{flag} {value:?}: give 1 to 64 letters, digits, '-', '_' or '.'");
    }
    Ok(value)
}
