//! The workers list, readiness and the Prometheus metrics.

use super::*;

#[utoipa::path(get, tag = "api", path = "/api/v1/workers", responses((status = 200, description = "Connected workers")))]
pub(crate) async fn workers(State(state): State<AppState>) -> ApiResult<Json<Value>> {
    Ok(Json(state.engine.workers_view().await?))
}

#[utoipa::path(get, tag = "api", path = "/readyz", responses((status = 200, description = "Readiness: the database answers")))]
pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    if state.engine.ping().await {
        Json(json!({"status": "ready"})).into_response()
    } else {
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, "not ready", "the database does not answer")
            .into_response()
    }
}

#[utoipa::path(get, tag = "api", path = "/metrics", responses((status = 200, description = "Prometheus metrics")))]
pub(crate) async fn metrics(State(state): State<AppState>) -> ApiResult<Response> {
    let counters = &state.engine.counters;
    let mut text = String::new();
    let load = |counter: &std::sync::atomic::AtomicU64| counter.load(Ordering::Relaxed);
    let counted = [
        ("abs_http_requests_total", "HTTP requests served.", load(&state.requests)),
        ("abs_jobs_claimed_total", "Jobs leased to workers.", load(&counters.claims)),
        (
            "abs_claim_polls_total",
            "Looks at the queue by waiting claims.",
            load(&counters.claim_polls),
        ),
        (
            "abs_store_write_transactions_total",
            "Write transactions begun on the database.",
            state.engine.write_transactions(),
        ),
        ("abs_jobs_completed_total", "Job results accepted.", load(&counters.completions)),
        ("abs_jobs_failed_total", "Failures reported by workers.", load(&counters.failures)),
        ("abs_leases_expired_total", "Leases that ran out.", load(&counters.expired)),
        (
            "abs_attempts_retried_total",
            "Jobs queued again after a failed or expired attempt.",
            load(&counters.retries),
        ),
        (
            "abs_attempts_released_total",
            "Attempts given back unfinished by workers shutting down.",
            load(&counters.releases),
        ),
        (
            "abs_learner_states_sent_total",
            "Learner states sent to workers in full.",
            load(&counters.states_sent),
        ),
        (
            "abs_learner_states_reused_total",
            "Warm starts from a learner state the worker already held.",
            load(&counters.states_reused),
        ),
        (
            "abs_learner_state_deltas_total",
            "Learner states that came from workers as deltas onto the state they started from.",
            load(&counters.state_deltas),
        ),
        (
            "abs_learner_states_made_whole_total",
            "Learner-state deltas composed and stored whole, ending their chains.",
            load(&counters.states_made_whole),
        ),
        ("abs_stale_attempts_total", "Calls refused for a stale attempt.", load(&counters.stale)),
        (
            "abs_worker_quarantines_total",
            "Workers quarantined after attempts failed or refused in a row.",
            load(&counters.quarantines),
        ),
        (
            "abs_completion_seconds_total",
            "Seconds spent storing job results.",
            load(&counters.completion_micros) / 1_000_000,
        ),
    ];
    for (name, help, value) in counted {
        text.push_str(&format!("# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}\n"));
    }
    let (counts, online) = state.engine.counts_view().await?;
    text.push_str("# HELP abs_experiments Experiments by status.\n# TYPE abs_experiments gauge\n");
    for (_, key, value) in counts.iter().filter(|c| c.0 == "experiments") {
        text.push_str(&format!("abs_experiments{{status=\"{key}\"}} {value}\n"));
    }
    text.push_str("# HELP abs_jobs Jobs queued and leased (the work in hand; finished jobs are history).\n# TYPE abs_jobs gauge\n");
    for (_, key, value) in counts.iter().filter(|c| c.0 == "jobs") {
        text.push_str(&format!("abs_jobs{{state=\"{key}\"}} {value}\n"));
    }
    text.push_str(&format!("# HELP abs_workers_online Workers heard from in the last 30 s.\n# TYPE abs_workers_online gauge\nabs_workers_online {online}\n"));
    let quarantined =
        counts.iter().find(|c| c.0 == "workers" && c.1 == "quarantined").map_or(0, |c| c.2);
    text.push_str(&format!("# HELP abs_workers_quarantined Workers given no job for now: their attempts failed or their results were refused too often in a row.\n# TYPE abs_workers_quarantined gauge\nabs_workers_quarantined {quarantined}\n"));
    state.engine.latencies.render(&mut text);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], Body::from(text)).into_response())
}
