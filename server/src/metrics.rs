//! Latency histograms for `/metrics` (Prometheus text format): HTTP requests by method and
//! route, gRPC calls by method, and job attempts by kind. Labels come from fixed sets (route
//! templates, not paths; the protocol's methods; the job kinds), so their number is bounded.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds (seconds) of the request buckets.
const REQUEST_BUCKETS: &[f64] =
    &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];

/// Upper bounds (seconds) of the job-attempt buckets (an IRL iteration takes seconds to
/// minutes).
const JOB_BUCKETS: &[f64] =
    &[0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0];

/// Most distinct label sets one family keeps; later ones are counted under `other`.
const MAX_SERIES: usize = 256;

#[derive(Debug, Clone)]
struct Series {
    counts: Vec<u64>,
    count: u64,
    sum: f64,
}

/// One histogram family: a series per label set.
#[derive(Debug)]
pub struct Histogram {
    name: &'static str,
    help: &'static str,
    buckets: &'static [f64],
    series: Mutex<BTreeMap<String, Series>>,
}

impl Histogram {
    const fn new(name: &'static str, help: &'static str, buckets: &'static [f64]) -> Histogram {
        Histogram { name, help, buckets, series: Mutex::new(BTreeMap::new()) }
    }

    /// Count one observation under `labels` (already rendered, e.g. `method="GET"`).
    pub fn observe(&self, labels: String, elapsed: Duration) {
        let seconds = elapsed.as_secs_f64();
        let mut series = self.series.lock().unwrap_or_else(|e| e.into_inner());
        let labels = if series.len() >= MAX_SERIES && !series.contains_key(&labels) {
            "other=\"true\"".to_owned()
        } else {
            labels
        };
        let entry = series.entry(labels).or_insert_with(|| Series {
            counts: vec![0; self.buckets.len()],
            count: 0,
            sum: 0.0,
        });
        for (count, bound) in entry.counts.iter_mut().zip(self.buckets) {
            if seconds <= *bound {
                *count += 1;
            }
        }
        entry.count += 1;
        entry.sum += seconds;
    }

    /// The family in Prometheus text format.
    pub fn render(&self, out: &mut String) {
        let name = self.name;
        let _ = writeln!(out, "# HELP {name} {}\n# TYPE {name} histogram", self.help);
        let series = self.series.lock().unwrap_or_else(|e| e.into_inner()).clone();
        for (labels, series) in series {
            for (count, bound) in series.counts.iter().zip(self.buckets) {
                let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{bound}\"}} {count}");
            }
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", series.count);
            let _ = writeln!(out, "{name}_sum{{{labels}}} {}", series.sum);
            let _ = writeln!(out, "{name}_count{{{labels}}} {}", series.count);
        }
    }
}

/// A label value with `\`, `"` and newlines escaped.
pub fn label(value: &str) -> String {
    value.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// This replica's histograms.
#[derive(Debug)]
pub struct Latencies {
    /// HTTP requests by method, route template and status class.
    pub http: Histogram,
    /// gRPC calls by method.
    pub grpc: Histogram,
    /// Job attempts that succeeded, from lease to accepted result, by job kind.
    pub jobs: Histogram,
}

impl Default for Latencies {
    fn default() -> Latencies {
        Latencies {
            http: Histogram::new(
                "abs_http_request_duration_seconds",
                "HTTP requests, from arrival to the response's head.",
                REQUEST_BUCKETS,
            ),
            grpc: Histogram::new(
                "abs_grpc_call_duration_seconds",
                "Worker calls (a claim includes its wait for a job).",
                REQUEST_BUCKETS,
            ),
            jobs: Histogram::new(
                "abs_job_attempt_duration_seconds",
                "Successful job attempts, from lease to accepted result (an IRL iteration for \
                 train_iteration).",
                JOB_BUCKETS,
            ),
        }
    }
}

impl Latencies {
    /// Every family.
    pub fn render(&self, out: &mut String) {
        self.http.render(out);
        self.grpc.render(out);
        self.jobs.render(out);
    }
}

/// Records a gRPC call's duration when dropped.
pub struct CallTimer<'a> {
    histogram: &'a Histogram,
    method: &'static str,
    started: std::time::Instant,
}

impl<'a> CallTimer<'a> {
    /// Start timing `method`.
    pub fn start(histogram: &'a Histogram, method: &'static str) -> CallTimer<'a> {
        CallTimer { histogram, method, started: std::time::Instant::now() }
    }
}

impl Drop for CallTimer<'_> {
    fn drop(&mut self) {
        self.histogram.observe(format!("method=\"{}\"", self.method), self.started.elapsed());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_histogram_counts_cumulatively_and_renders_every_bucket() {
        let histogram = Histogram::new("t_seconds", "test", &[0.1, 1.0]);
        histogram.observe("a=\"x\"".into(), Duration::from_millis(50));
        histogram.observe("a=\"x\"".into(), Duration::from_millis(500));
        histogram.observe("a=\"x\"".into(), Duration::from_secs(5));
        let mut out = String::new();
        histogram.render(&mut out);
        assert!(out.contains("t_seconds_bucket{a=\"x\",le=\"0.1\"} 1\n"), "{out}");
        assert!(out.contains("t_seconds_bucket{a=\"x\",le=\"1\"} 2\n"), "{out}");
        assert!(out.contains("t_seconds_bucket{a=\"x\",le=\"+Inf\"} 3\n"), "{out}");
        assert!(out.contains("t_seconds_count{a=\"x\"} 3\n"), "{out}");
    }

    #[test]
    fn label_sets_beyond_the_bound_share_one_series() {
        let histogram = Histogram::new("t_seconds", "test", &[1.0]);
        for index in 0..MAX_SERIES + 10 {
            histogram.observe(format!("a=\"{index}\""), Duration::from_millis(1));
        }
        let series = histogram.series.lock().unwrap_or_else(|e| e.into_inner());
        assert_eq!(series.len(), MAX_SERIES + 1);
        assert_eq!(series["other=\"true\""].count, 10);
    }
}
