//! Teleoperation over a WebSocket (`GET /api/v1/teleop`): the server flies a world of the
//! chosen task at real-time pace (one control period per step, or faster with `speed`), sends
//! what the camera sees after every step, takes the pilot's current action, and records
//! episodes that the pilot can save as a demonstration set.
//!
//! Client messages (JSON text): `{"type": "start", "task", "seed"?, "speed"?}` (a new episode),
//! `{"type": "action", "index"}` (held until the next one), `{"type": "record", "on"}`,
//! `{"type": "save", "name"}`. Server messages: `{"type": "frame", "task", "step", "horizon",
//! "camera": [cx, cy, ugv_x, ugv_y, ra_i, ra_a], "ugvs": [[x, y] × 3], "in_view", "action",
//! "recording", "episodes", "recorded_steps", "done"}`, `{"type": "saved", "id", "episodes",
//! "steps"}` and `{"type": "error", "detail"}`.
//!
//! Saving changes state, so with an API token set the WebSocket needs it — in the
//! `Sec-WebSocket-Protocol` header (never the URL, which gets logged), as the subprotocol
//! `abs-token.<the token's bytes in hex>` beside `abs-teleop`. Sessions are capped
//! (`--teleop-sessions`), each session's recording is bounded, and the world steps on the
//! blocking pool, so no number of pilots delays REST or gRPC.

use std::time::Duration;

use abs_core::Task;
use abs_core::demonstration::{DemonstrationSet, Episode};
use abs_core::sim::{CameraReading, World, WorldConfig};
use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::json;

use super::AppState;
use super::problem::Problem;
use crate::coordinator::store::now_ms;

#[derive(Debug, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
enum ClientMessage {
    Start {
        task: Task,
        #[serde(default)]
        seed: Option<u64>,
        #[serde(default)]
        speed: Option<f64>,
    },
    Action {
        index: usize,
    },
    Record {
        on: bool,
    },
    Save {
        name: String,
    },
}

/// The subprotocol the teleop WebSocket speaks.
pub const PROTOCOL: &str = "abs-teleop";

/// Largest message a pilot may send.
const MAX_MESSAGE_BYTES: usize = 4096;

/// Most steps one session keeps recorded before it must save (about 75 combined episodes).
pub const MAX_RECORDED_STEPS: usize = 10_000;

/// One pilot's session: the world, the held action and the recording.
struct Session {
    task: Task,
    world: World,
    reading: CameraReading,
    action: usize,
    period: Duration,
    recording: Option<Episode>,
    episodes: Vec<Episode>,
}

/// The action a task starts with: forward, holding altitude where the task can climb.
fn neutral(task: Task) -> usize {
    task.actions()
        .find(|a| {
            a.lateral.is_none_or(|l| l.name() == "forward")
                && a.vertical.is_none_or(|v| v.name() == "hold")
        })
        .map_or(0, |a| a.index)
}

fn push_observation(episode: &mut Episode, task: Task, reading: &CameraReading) {
    let mut state = vec![0.0; task.state_width()];
    reading.write_task_state(task, &mut state);
    episode.states.push(state);
    episode.camera.get_or_insert_with(Vec::new).push(reading.state().to_vec());
    episode.in_view.get_or_insert_with(Vec::new).push(reading.all_in_view);
}

impl Session {
    fn new(task: Task, seed: u64, speed: f64) -> Session {
        let config = WorldConfig::default();
        let mut world = World::new(task, config);
        // Teleop worlds draw from the training half of the seed space, like demonstrations.
        let reading = world.reset(abs_core::evaluation::training_seed(seed));
        let period = Duration::from_secs_f64(config.timing.control_period / speed);
        Session {
            task,
            world,
            reading,
            action: neutral(task),
            period,
            recording: None,
            episodes: Vec::new(),
        }
    }

    fn recorded_steps(&self) -> usize {
        self.episodes.iter().map(Episode::steps).sum::<usize>()
            + self.recording.as_ref().map_or(0, Episode::steps)
    }

    fn step(&mut self) {
        if self.world.finished() {
            self.stop_recording();
            return;
        }
        if self.recording.is_some() && self.recorded_steps() >= MAX_RECORDED_STEPS {
            // Full: the episode so far is kept; saving empties the recording.
            self.stop_recording();
        }
        let before = self.reading;
        self.reading = self.world.step(self.action);
        if let Some(episode) = self.recording.as_mut() {
            if episode.states.is_empty() {
                push_observation(episode, self.task, &before);
            }
            episode.actions.push(self.action as i64);
            push_observation(episode, self.task, &self.reading);
        }
        if self.world.finished() {
            self.stop_recording();
        }
    }

    fn stop_recording(&mut self) {
        if let Some(episode) = self.recording.take()
            && !episode.actions.is_empty()
        {
            self.episodes.push(episode);
        }
    }

    fn frame(&self) -> String {
        let r = &self.reading;
        json!({
            "type": "frame", "task": self.task.name(), "step": self.world.step_index(),
            "horizon": self.task.horizon(), "camera": r.state(), "ugvs": r.ugv_pixels,
            "in_view": r.all_in_view, "action": self.action, "recording": self.recording.is_some(),
            "episodes": self.episodes.len(),
            "recorded_steps": self.recorded_steps(),
            "done": self.world.finished(),
        })
        .to_string()
    }
}

/// The token a client offers as a subprotocol (`abs-token.<hex>`), decoded.
fn offered_token(headers: &HeaderMap) -> Option<String> {
    let offered = headers.get(header::SEC_WEBSOCKET_PROTOCOL)?.to_str().ok()?;
    let hex = offered.split(',').find_map(|p| p.trim().strip_prefix("abs-token."))?;
    if hex.len() % 2 != 0 {
        return None;
    }
    let bytes: Option<Vec<u8>> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(hex.get(i..i + 2)?, 16).ok())
        .collect();
    String::from_utf8(bytes?).ok()
}

/// `GET /api/v1/teleop`: upgrade to the teleoperation WebSocket (with the token when one is
/// set, and while a session slot is free).
pub async fn teleop(
    State(state): State<AppState>,
    headers: HeaderMap,
    upgrade: WebSocketUpgrade,
) -> Response {
    if let Some(token) = &state.token {
        let given = offered_token(&headers);
        if !given.is_some_and(|given| crate::auth::constant_time_eq(&given, token)) {
            return Problem::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "teleoperation needs the API token, offered as the WebSocket subprotocol \
                 abs-token.<the token in hex> beside abs-teleop",
            )
            .into_response();
        }
    }
    let Ok(slot) = state.teleop_sessions.clone().try_acquire_owned() else {
        return Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "too many sessions",
            "every teleoperation session is in use (--teleop-sessions); try again later",
        )
        .into_response();
    };
    // A pilot's messages are a few dozen bytes.
    upgrade.protocols([PROTOCOL]).max_message_size(MAX_MESSAGE_BYTES).on_upgrade(
        move |socket| async move {
            run(state, socket).await;
            drop(slot);
        },
    )
}

fn error(detail: impl Into<String>) -> Message {
    Message::Text(json!({"type": "error", "detail": detail.into()}).to_string().into())
}

async fn run(state: AppState, mut socket: WebSocket) {
    let mut session: Option<Session> = None;
    let mut ticker = tokio::time::interval(Duration::from_secs(3600));
    let closed = state.engine.closed();
    tokio::pin!(closed);
    loop {
        tokio::select! {
            () = &mut closed => return,
            _ = ticker.tick() => {
                if let Some(mut stepping) = session.take_if(|s| !s.world.finished()) {
                    // The world steps on the blocking pool, never on the async runtime.
                    let Ok((stepped, frame)) = tokio::task::spawn_blocking(move || {
                        stepping.step();
                        let frame = stepping.frame();
                        (stepping, frame)
                    })
                    .await
                    else {
                        return;
                    };
                    session = Some(stepped);
                    if socket.send(Message::Text(frame.into())).await.is_err() {
                        return;
                    }
                }
            }
            message = socket.recv() => {
                let Some(Ok(message)) = message else { return };
                let Message::Text(text) = message else { continue };
                let reply = match serde_json::from_str::<ClientMessage>(&text) {
                    Err(e) => Some(error(format!("bad message: {e}"))),
                    Ok(ClientMessage::Start { task, seed, speed }) => {
                        let speed = speed.unwrap_or(1.0);
                        if !(speed.is_finite() && (0.1..=50.0).contains(&speed)) {
                            Some(error("speed must be between 0.1 and 50"))
                        } else {
                            // A new episode of the same task keeps what was recorded so far.
                            let seed = seed.unwrap_or_else(|| now_ms() as u64);
                            let mut fresh = Session::new(task, seed, speed);
                            if let Some(mut previous) = session.take()
                                && previous.task == task
                            {
                                previous.stop_recording();
                                fresh.episodes = previous.episodes;
                            }
                            ticker = tokio::time::interval(fresh.period);
                            ticker.tick().await;
                            let frame = fresh.frame();
                            session = Some(fresh);
                            Some(Message::Text(frame.into()))
                        }
                    }
                    Ok(ClientMessage::Action { index }) => match session.as_mut() {
                        Some(s) if index < s.task.action_count() => { s.action = index; None }
                        Some(s) => Some(error(format!("action {index} is outside {}'s table (0 to {})", s.task, s.task.action_count() - 1))),
                        None => Some(error("start a session first")),
                    },
                    Ok(ClientMessage::Record { on }) => match session.as_mut() {
                        Some(s) if on && s.recorded_steps() >= MAX_RECORDED_STEPS => Some(error(format!(
                            "the recording holds {MAX_RECORDED_STEPS} steps, as much as a session keeps: save it first"
                        ))),
                        Some(s) => {
                            if on && s.recording.is_none() && !s.world.finished() {
                                s.recording = Some(Episode::default());
                            } else if !on {
                                s.stop_recording();
                            }
                            Some(Message::Text(s.frame().into()))
                        }
                        None => Some(error("start a session first")),
                    },
                    Ok(ClientMessage::Save { name }) => match session.as_mut() {
                        Some(s) => {
                            s.stop_recording();
                            if s.episodes.is_empty() {
                                Some(error("nothing recorded yet"))
                            } else if name.trim().is_empty() {
                                Some(error("name the set"))
                            } else if name.chars().count() > super::problem::MAX_NAME_CHARS {
                                Some(error(format!("a set's name has at most {} characters", super::problem::MAX_NAME_CHARS)))
                            } else {
                                let set = DemonstrationSet {
                                    task: s.task,
                                    name: name.trim().to_owned(),
                                    source: "teleop".into(),
                                    episodes: s.episodes.clone(),
                                };
                                match state.engine.store_demonstration(&set).await {
                                    Ok((view, id, _)) => {
                                        s.episodes.clear();
                                        Some(Message::Text(json!({"type": "saved", "id": id, "episodes": view["episodes"], "steps": view["steps"]}).to_string().into()))
                                    }
                                    Err(refusal) => Some(error(refusal.to_string())),
                                }
                            }
                        }
                        None => Some(error("start a session first")),
                    },
                };
                if let Some(reply) = reply
                    && socket.send(reply).await.is_err()
                {
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_stops_when_the_session_holds_its_most_steps() {
        let mut session = Session::new(Task::Climb, 1, 1.0);
        let mut episodes = 0;
        while session.recorded_steps() < MAX_RECORDED_STEPS && episodes < 1_000 {
            session = Session {
                episodes: std::mem::take(&mut session.episodes),
                ..Session::new(Task::Climb, episodes, 1.0)
            };
            session.recording = Some(Episode::default());
            while !session.world.finished() && session.recording.is_some() {
                session.step();
            }
            episodes += 1;
        }
        assert!(session.recorded_steps() <= MAX_RECORDED_STEPS + 1, "{}", session.recorded_steps());
        assert!(session.recorded_steps() >= MAX_RECORDED_STEPS - Task::Climb.horizon());
        // Full: stepping on records nothing more.
        session.recording = Some(Episode::default());
        let before = session.recorded_steps();
        session.step();
        assert!(session.recording.is_none());
        assert_eq!(session.recorded_steps(), before);
    }
}
