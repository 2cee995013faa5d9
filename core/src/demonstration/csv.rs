//! CSV demonstrations: a header row, then one row per state.
//!
//! Columns: `episode`, `step`, the task's layout (e.g. `ra_i, ra_a`), `action`; optionally
//! `in_view` and the six `camera_*` columns (`camera_cx`, ..., `camera_ra_a`). Rows of an
//! episode are contiguous with steps 0, 1, 2, ...; an episode's last row may leave `action`
//! empty: it is the final observation.

use std::collections::HashSet;

use super::{DemonstrationSet, EPISODE_OVERHEAD, Episode, Error, ReadOptions, parsed_bytes};
use crate::task::{StateVariable, Task};

fn csv_error(line: u64, message: impl Into<String>) -> Error {
    Error::Csv { line, message: message.into() }
}

/// The columns a file for `task` has, optional ones included.
fn expected_header(task: Task) -> Vec<String> {
    let mut columns = vec!["episode".to_owned(), "step".to_owned()];
    columns.extend(task.state_layout().iter().map(|v| v.name().to_owned()));
    columns.push("action".to_owned());
    columns
}

fn camera_columns() -> Vec<String> {
    StateVariable::ALL.iter().map(|v| format!("camera_{}", v.name())).collect()
}

fn parse_index(text: &str, column: &str, line: u64) -> Result<i64, Error> {
    text.trim()
        .parse::<i64>()
        .map_err(|_| csv_error(line, format!("{column} is {text:?}, not a whole number")))
}

fn parse_number(text: &str, column: &str, line: u64, at: &str) -> Result<f64, Error> {
    // NaN and infinities parse here and are rejected, with their step, by validation.
    text.trim()
        .parse::<f64>()
        .map_err(|_| csv_error(line, format!("{at}: {column} is {text:?}, not a number")))
}

fn parse_flag(text: &str, line: u64, at: &str) -> Result<bool, Error> {
    match text.trim() {
        "true" | "True" | "1" => Ok(true),
        "false" | "False" | "0" => Ok(false),
        other => {
            Err(csv_error(line, format!("{at}: in_view is {other:?}, expected true or false")))
        }
    }
}

/// Parse (but do not validate) a CSV demonstration set for `task`.
pub fn read(bytes: &[u8], task: Task, options: &ReadOptions) -> Result<DemonstrationSet, Error> {
    let mut reader =
        ::csv::ReaderBuilder::new().has_headers(true).flexible(true).from_reader(bytes);
    let header: Vec<String> = reader
        .headers()
        .map_err(|error| csv_error(1, format!("cannot read the header: {error}")))?
        .iter()
        .map(|column| column.trim().to_owned())
        .collect();
    let required = expected_header(task);
    if header.len() < required.len() || header[..required.len()] != required[..] {
        return Err(csv_error(
            1,
            format!(
                "the header must start with {} for {task}; found {}",
                required.join(","),
                header.join(",")
            ),
        ));
    }
    let extra = &header[required.len()..];
    let in_view_column = extra.iter().position(|c| c == "in_view").map(|p| p + required.len());
    let camera_names = camera_columns();
    let camera_positions: Vec<Option<usize>> = camera_names
        .iter()
        .map(|name| extra.iter().position(|c| c == name).map(|p| p + required.len()))
        .collect();
    for column in extra {
        if column != "in_view" && !camera_names.contains(column) {
            return Err(csv_error(
                1,
                format!(
                    "unknown column {column:?}: after action only in_view and camera_* columns may follow"
                ),
            ));
        }
    }
    let camera_positions: Option<Vec<usize>> = match camera_positions.iter().flatten().count() {
        0 => None,
        6 => Some(camera_positions.into_iter().flatten().collect()),
        _ => {
            return Err(csv_error(
                1,
                format!("camera columns come as a set of six: {}", camera_names.join(",")),
            ));
        }
    };

    let width = task.state_width();
    let action_column = 2 + width;
    // What each row and episode will cost once read, charged before it is kept.
    let row_cost = parsed_bytes(1, width, camera_positions.is_some() || in_view_column.is_some());
    let limit = options.max_parsed_bytes.unwrap_or(usize::MAX);
    let mut cost = 0usize;
    let mut episodes: Vec<Episode> = Vec::new();
    let mut seen_episodes = HashSet::new();
    let mut current_id: Option<i64> = None;
    let mut final_seen = false;
    for record in reader.records() {
        let record = record.map_err(|error| {
            let line = error.position().map_or(0, |p| p.line());
            csv_error(line, error.to_string())
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.len() != header.len() {
            return Err(csv_error(
                line,
                format!("the row has {} fields, the header {}", record.len(), header.len()),
            ));
        }
        let episode_id = parse_index(&record[0], "episode", line)?;
        let step = parse_index(&record[1], "step", line)?;
        cost = cost.saturating_add(row_cost);
        if current_id != Some(episode_id) {
            cost = cost.saturating_add(EPISODE_OVERHEAD);
        }
        if cost > limit {
            return Err(Error::TooLarge { at: format!("CSV line {line}: "), limit });
        }
        if current_id != Some(episode_id) {
            if !seen_episodes.insert(episode_id) {
                return Err(csv_error(
                    line,
                    format!(
                        "episode {episode_id} appears again after other episodes; keep each episode's rows together"
                    ),
                ));
            }
            current_id = Some(episode_id);
            final_seen = false;
            episodes.push(Episode {
                camera: camera_positions.as_ref().map(|_| Vec::new()),
                in_view: in_view_column.map(|_| Vec::new()),
                ..Episode::default()
            });
        }
        let episode_index = episodes.len() - 1;
        let episode = &mut episodes[episode_index];
        let expected_step = episode.states.len() as i64;
        if step != expected_step {
            return Err(csv_error(
                line,
                format!(
                    "episode {episode_id}: step {step} where step {expected_step} was expected"
                ),
            ));
        }
        let at = format!("episode {episode_index}, step {step}");
        if final_seen {
            return Err(csv_error(
                line,
                format!(
                    "{at}: a row follows the episode's final observation (the row with no action)"
                ),
            ));
        }
        let mut state = Vec::with_capacity(width);
        for (offset, variable) in task.state_layout().iter().enumerate() {
            state.push(parse_number(&record[2 + offset], variable.name(), line, &at)?);
        }
        episode.states.push(state);
        let action = record[action_column].trim();
        if action.is_empty() {
            final_seen = true;
        } else {
            let value = action.parse::<i64>().map_err(|_| {
                csv_error(line, format!("{at}: action is {action:?}, not a whole number"))
            })?;
            episode.actions.push(value);
        }
        if let (Some(column), Some(flags)) = (in_view_column, episode.in_view.as_mut()) {
            flags.push(parse_flag(&record[column], line, &at)?);
        }
        if let (Some(positions), Some(rows)) = (&camera_positions, episode.camera.as_mut()) {
            let mut row = Vec::with_capacity(6);
            for (position, name) in positions.iter().zip(&camera_names) {
                row.push(parse_number(&record[*position], name, line, &at)?);
            }
            rows.push(row);
        }
    }
    Ok(DemonstrationSet::from_episodes(task, options, episodes))
}

/// Serialise a validated set as CSV (optional columns only if every episode has them).
pub fn write(set: &DemonstrationSet) -> Result<Vec<u8>, Error> {
    let mut header = expected_header(set.task);
    let has_in_view = set.episodes.iter().all(|e| e.in_view.is_some());
    let has_camera = set.episodes.iter().all(|e| e.camera.is_some());
    if has_in_view {
        header.push("in_view".to_owned());
    }
    if has_camera {
        header.extend(camera_columns());
    }
    let mut writer = ::csv::Writer::from_writer(Vec::new());
    let fail = |error: ::csv::Error| csv_error(0, format!("cannot write: {error}"));
    writer.write_record(&header).map_err(fail)?;
    let mut fields: Vec<String> = Vec::with_capacity(header.len());
    for (episode_index, episode) in set.episodes.iter().enumerate() {
        for (step, state) in episode.states.iter().enumerate() {
            fields.clear();
            fields.push(episode_index.to_string());
            fields.push(step.to_string());
            fields.extend(state.iter().map(|v| v.to_string()));
            fields.push(episode.actions.get(step).map(|a| a.to_string()).unwrap_or_default());
            if let (true, Some(flags)) = (has_in_view, &episode.in_view) {
                fields.push(flags[step].to_string());
            }
            if let (true, Some(rows)) = (has_camera, &episode.camera) {
                fields.extend(rows[step].iter().map(|v| v.to_string()));
            }
            writer.write_record(&fields).map_err(fail)?;
        }
    }
    writer.into_inner().map_err(|error| csv_error(0, format!("cannot write: {error}")))
}
