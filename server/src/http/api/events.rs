//! The event streams: one experiment's and every experiment's, replayed from the store and then live, in capped slots.

use super::*;

/// An event as sent; `floor`, on the global stream on Postgres, goes into its id as a cursor
/// (`<id>.<floor>`): every event of a transaction below the floor had been sent before it, so a
/// client that reconnects with it misses none (and may see one again).
pub(super) fn sse_event(event: &Event, floor: Option<i64>) -> SseEvent {
    let mut data = event.data.clone();
    crate::coordinator::views::strings_for_big_seeds(&mut data);
    let id = match floor {
        Some(floor) => format!("{}.{floor}", event.id),
        None => event.id.to_string(),
    };
    SseEvent::default()
        .id(id)
        .event(event.kind.clone())
        .data(json!({"experiment": event.experiment_id.map(|e| e.to_string()), "kind": event.kind, "data": data}).to_string())
}

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments/{id}/events", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Server-Sent Events: the experiment's progress, replayed from the start (or after Last-Event-ID), then live")))]
pub(crate) async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    let key = id_of(&id, "experiment")?;
    let slot = stream_slot(&state, &headers, &extensions)?;
    // An experiment's events follow commit order: its stream replays after a plain id.
    let after = match last_event_id(&headers) {
        Some(Replay::After(id) | Replay::Cursor { id, .. }) => id,
        None => 0,
    };
    event_stream(&state, slot, Some(key), Replay::After(after)).await
}

/// A slot for an event stream: anonymous ones are capped in all and per client address;
/// a client showing the API token (when one is set) takes one of its own.
pub(super) fn stream_slot(
    state: &AppState,
    headers: &HeaderMap,
    extensions: &axum::http::Extensions,
) -> ApiResult<crate::http::streams::Slot> {
    let client = extensions
        .get::<axum::extract::ConnectInfo<crate::http::ClientAddr>>()
        .map(|info| info.0.0.ip());
    let authenticated = state.token.as_ref().is_some_and(|token| {
        let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        crate::auth::bearer_matches(given, token)
    });
    state.event_streams.take(client, authenticated).map_err(|full| {
        let detail = match full {
            crate::http::streams::Full::Client => {
                "this client has as many event streams open as one client may \
                 (--max-event-streams-per-client); close one, or show the API token"
            }
            crate::http::streams::Full::All => {
                "every event stream is in use (--max-event-streams); try again later"
            }
        };
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, "too many streams", detail)
    })
}

#[utoipa::path(get, tag = "api", path = "/api/v1/events", responses((status = 200, description = "Server-Sent Events of every experiment: live, or replayed after Last-Event-ID")))]
pub(crate) async fn all_events(
    State(state): State<AppState>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    // Without Last-Event-ID the stream starts now; with it, it replays what was missed.
    let replay = last_event_id(&headers).unwrap_or(Replay::After(i64::MAX));
    let slot = stream_slot(&state, &headers, &extensions)?;
    event_stream(&state, slot, None, replay).await
}

/// Where a stream's replay starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Replay {
    /// After this event id (`i64::MAX`: nothing, live events only).
    After(i64),
    /// A global stream's cursor (`<id>.<floor>`): every event of a transaction from the floor
    /// on.
    Cursor { id: i64, floor: i64 },
}

pub(super) fn last_event_id(headers: &HeaderMap) -> Option<Replay> {
    let text = headers.get("last-event-id").and_then(|v| v.to_str().ok())?;
    match text.split_once('.') {
        Some((id, floor)) => {
            Some(Replay::Cursor { id: id.parse().ok()?, floor: floor.parse().ok()? })
        }
        None => text.parse().ok().map(Replay::After),
    }
}

/// Most events replayed to one client of the global stream.
pub(super) const REPLAY_LIMIT: i64 = 10_000;

/// Stored events after `after` (of one experiment, or all), then live ones: this replica's and
/// every other's, as the engine's fan-out hears them.
pub(super) async fn event_stream(
    state: &AppState,
    permit: crate::http::streams::Slot,
    experiment: Option<i64>,
    replay: Replay,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>> + use<>>> {
    // Subscribe first, then read the stored events, so nothing falls between the two; a live
    // event that the backlog already held is dropped by its id. Ids are not in commit order
    // across experiments, so the live side is filtered by what the backlog held, not by id.
    let live = state.engine.subscribe();
    let backlog: Vec<Event> = match replay {
        Replay::After(i64::MAX) => Vec::new(),
        Replay::After(after) => state.engine.stored_events(experiment, after, REPLAY_LIMIT).await?,
        Replay::Cursor { floor, .. } => {
            state.engine.stored_events_from(floor, REPLAY_LIMIT).await?
        }
    };
    // The global stream's ids carry the settled floor where there is one (Postgres).
    let engine = state.engine.clone();
    let replayed: std::collections::HashSet<i64> = backlog.iter().map(|e| e.id).collect();
    // The stream ends when the coordinator shuts down, so a graceful shutdown does not wait
    // on open event streams.
    let closed = Box::pin(state.engine.closed());
    let stream = futures_util::stream::unfold(
        // The stream's slot (`permit`) is held for as long as the stream lives.
        (std::collections::VecDeque::from(backlog), live, replayed, closed, permit),
        move |(mut backlog, mut live, replayed, mut closed, permit)| {
            let engine = engine.clone();
            let floor = move || if experiment.is_none() { engine.settled_floor() } else { None };
            async move {
                if let Some(event) = backlog.pop_front() {
                    let sent = sse_event(&event, floor());
                    return Some((Ok(sent), (backlog, live, replayed, closed, permit)));
                }
                loop {
                    let received = tokio::select! {
                        received = live.recv() => received,
                        () = &mut closed => return None,
                    };
                    match received {
                        Ok(event)
                            if experiment.is_none_or(|e| event.experiment_id == Some(e))
                                && !replayed.contains(&event.id) =>
                        {
                            return Some((
                                Ok(sse_event(&event, floor())),
                                (backlog, live, replayed, closed, permit),
                            ));
                        }
                        Ok(_) => {}
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                            // Fell behind: the client reconnects from its last id and replays.
                            return Some((
                                Ok(SseEvent::default().event("lagged").data("{}")),
                                (backlog, live, replayed, closed, permit),
                            ));
                        }
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
                    }
                }
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))))
}
