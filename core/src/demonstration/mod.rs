//! Demonstration sets: the in-memory type, its validation, its statistics, and the three file
//! formats (JSON, CSV, NumPy `.npz`) of docs/data.md.
//!
//! Every reader parses into the same [`DemonstrationSet`] and then runs the same
//! [`DemonstrationSet::validate`], so a rule holds whatever the format. Errors name the episode
//! and step at fault (both counted from 0, as in the CSV `episode` and `step` columns). No
//! input makes a reader panic.

pub mod csv;
pub mod json;
pub mod npy;
pub mod npz;

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use crate::metrics::{self, MeanStd, MetricsAccumulator};
use crate::task::{StateVariable, Task, UnknownTask};

/// Version of the JSON format written by [`json::write`]; readers accept this one and files
/// without a version.
pub const FORMAT_VERSION: u32 = 1;

/// One demonstration set: episodes of one task.
#[derive(Debug, Clone, PartialEq)]
pub struct DemonstrationSet {
    /// The task every episode demonstrates.
    pub task: Task,
    /// A human-readable name.
    pub name: String,
    /// Where the demonstrations came from (`synthetic`, `human`, `teleop`, ...).
    pub source: String,
    /// The episodes.
    pub episodes: Vec<Episode>,
}

/// One episode: states in the task's layout and the action taken in each.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// State rows in the task's layout; as many as `actions`, or one more (the final
    /// observation).
    pub states: Vec<Vec<f64>>,
    /// Action indices in the task's table.
    pub actions: Vec<i64>,
    /// Optional: the full Table I reading behind each state row (`cx, cy, ugv_x, ugv_y, ra_i,
    /// ra_a`), so that statistics can report both errors whatever the task's layout.
    pub camera: Option<Vec<Vec<f64>>>,
    /// Optional: whether all UGVs were in view in each state row.
    pub in_view: Option<Vec<bool>>,
}

impl Episode {
    /// Number of steps (actions).
    pub fn steps(&self) -> usize {
        self.actions.len()
    }
}

/// A file format for demonstrations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// The JSON document of docs/data.md.
    Json,
    /// A header row, then `episode, step, <layout>, action` rows.
    Csv,
    /// NumPy arrays `obs`, `acts` and `indices` or `terminal` in a zip archive.
    Npz,
}

impl Format {
    /// The format named by a file extension (`json`, `csv`, `npz`).
    pub fn from_extension(extension: &str) -> Result<Format, Error> {
        match extension.to_ascii_lowercase().as_str() {
            "json" => Ok(Format::Json),
            "csv" => Ok(Format::Csv),
            "npz" => Ok(Format::Npz),
            other => Err(Error::UnknownFormat(other.to_owned())),
        }
    }

    /// The format of a file path, from its extension.
    pub fn from_path(path: &std::path::Path) -> Result<Format, Error> {
        let extension = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        Format::from_extension(extension)
    }

    /// Whether the format itself records the task (only JSON does).
    pub fn carries_task(self) -> bool {
        self == Format::Json
    }
}

/// What a reader needs that a format may not carry.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// The task, required for CSV and NPZ; for JSON, if given, it must match the file's.
    pub task: Option<Task>,
    /// The set's name, for formats that do not carry one.
    pub name: Option<String>,
    /// The set's source, for formats that do not carry one.
    pub source: Option<String>,
    /// The most memory reading the set may take: its rows as [`parsed_bytes`] counts them (and,
    /// for NPZ, the decoded arrays the rows are cut from). Every reader refuses a set beyond
    /// it before allocating what would not fit (NPZ's arrays from their headers, before
    /// decoding them). `None`: no limit (files on the command line).
    pub max_parsed_bytes: Option<usize>,
}

/// What one state or camera row costs in memory beyond its numbers: the row's own vector and
/// its allocation.
pub const ROW_OVERHEAD: usize = 48;

/// What one episode costs in memory beyond its rows: its vectors and their allocations.
pub const EPISODE_OVERHEAD: usize = 256;

/// The memory a set of `rows` state rows of `width` numbers takes once read, with an action
/// per row and, when `camera`, a camera row and an in-view flag per row: every number as 8
/// bytes, every row its [`ROW_OVERHEAD`].
pub fn parsed_bytes(rows: usize, width: usize, camera: bool) -> usize {
    let state = 8 * width + ROW_OVERHEAD + 8;
    let extra = if camera { 8 * StateVariable::ALL.len() + ROW_OVERHEAD + 1 } else { 0 };
    rows.saturating_mul(state + extra)
}

/// The most memory a stored set of `task` with `steps` actions over `episodes` episodes takes
/// once read, camera rows included: each episode's final observation a row more, each episode
/// its [`EPISODE_OVERHEAD`] (what [`DemonstrationSet::parsed_bytes`] would count at most).
pub fn set_bytes(task: Task, steps: usize, episodes: usize) -> usize {
    parsed_bytes(steps.saturating_add(episodes), task.state_width(), true)
        .saturating_add(episodes.saturating_mul(EPISODE_OVERHEAD))
}

/// Parse and validate a demonstration set from bytes.
pub fn read(
    format: Format,
    bytes: &[u8],
    options: &ReadOptions,
) -> Result<DemonstrationSet, Error> {
    let set = match format {
        Format::Json => json::read(bytes, options)?,
        Format::Csv => csv::read(bytes, required_task(options)?, options)?,
        Format::Npz => npz::read(bytes, required_task(options)?, options)?,
    };
    set.validate()?;
    Ok(set)
}

/// Serialise a demonstration set.
pub fn write(format: Format, set: &DemonstrationSet) -> Result<Vec<u8>, Error> {
    set.validate()?;
    match format {
        Format::Json => json::write(set),
        Format::Csv => csv::write(set),
        Format::Npz => npz::write(set),
    }
}

fn required_task(options: &ReadOptions) -> Result<Task, Error> {
    options.task.ok_or(Error::TaskRequired)
}

/// Where a step is, for error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepLocation {
    /// Episode index, from 0.
    pub episode: usize,
    /// Step index within the episode, from 0.
    pub step: usize,
}

impl fmt::Display for StepLocation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "episode {}, step {}", self.episode, self.step)
    }
}

/// Everything that can be wrong with a demonstration file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A task name that is none of the four.
    #[error(transparent)]
    UnknownTask(#[from] UnknownTask),
    /// CSV and NPZ files do not say their task.
    #[error("this format does not record the task: give it (e.g. --task climb or ?task=climb)")]
    TaskRequired,
    /// The task given alongside a file disagrees with the file's own.
    #[error("the file is a {file} demonstration, but {given} was given as its task")]
    TaskMismatch {
        /// The file's task.
        file: Task,
        /// The task given.
        given: Task,
    },
    /// A file extension that names no format.
    #[error("unsupported format {0:?}: expected .json, .csv or .npz")]
    UnknownFormat(String),
    /// A JSON format version this build does not know.
    #[error("unsupported format_version {found}: this build reads version {FORMAT_VERSION}")]
    UnsupportedVersion {
        /// The version in the file.
        found: u64,
    },
    /// A set without episodes.
    #[error("the demonstration set has no episodes")]
    NoEpisodes,
    /// An episode without steps.
    #[error("episode {episode} is empty: it has no steps")]
    EmptyEpisode {
        /// Episode index.
        episode: usize,
    },
    /// A state row of the wrong width.
    #[error("{at}: the state has {found} values, but {task} states have {expected} ({layout})")]
    WrongWidth {
        /// Where.
        at: StepLocation,
        /// Values found.
        found: usize,
        /// Values expected.
        expected: usize,
        /// The task.
        task: Task,
        /// The layout's names, comma-separated.
        layout: String,
    },
    /// A NaN or infinite value.
    #[error("{at}: {variable} is {value}, but states must be finite numbers")]
    NotFinite {
        /// Where.
        at: StepLocation,
        /// The variable's name.
        variable: String,
        /// The value (NaN or ±inf).
        value: f64,
    },
    /// An action index outside the task's table.
    #[error("{at}: action {action} is outside {task}'s action table (0 to {last})")]
    ActionOutOfRange {
        /// Where.
        at: StepLocation,
        /// The action given.
        action: i64,
        /// The task.
        task: Task,
        /// The last valid index.
        last: usize,
    },
    /// States and actions that do not pair up.
    #[error(
        "episode {episode}: {states} states for {actions} actions; an episode has one state per action, or one more (the final observation)"
    )]
    StateCount {
        /// Episode index.
        episode: usize,
        /// State rows.
        states: usize,
        /// Actions.
        actions: usize,
    },
    /// An optional per-state field whose length differs from the states'.
    #[error("episode {episode}: {field} has {found} rows, but the episode has {expected} states")]
    FieldLength {
        /// Episode index.
        episode: usize,
        /// The field (`camera`, `in_view`).
        field: &'static str,
        /// Rows found.
        found: usize,
        /// Rows expected.
        expected: usize,
    },
    /// A camera row that is not six values.
    #[error(
        "{at}: the camera row has {found} values, but it has 6 (cx, cy, ugv_x, ugv_y, ra_i, ra_a)"
    )]
    CameraWidth {
        /// Where.
        at: StepLocation,
        /// Values found.
        found: usize,
    },
    /// Malformed JSON.
    #[error("invalid JSON{location}: {message}")]
    Json {
        /// `at episode 2, step 5` style location, or empty.
        location: String,
        /// What the parser said.
        message: String,
    },
    /// Malformed CSV.
    #[error("CSV line {line}: {message}")]
    Csv {
        /// Line number, from 1.
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// Malformed NPZ.
    #[error("NPZ: {0}")]
    Npz(String),
    /// A set that would take more memory once read than the reader may use.
    #[error(
        "{at}the set takes more than {limit} bytes of memory to read (every number 8 bytes, every row {ROW_OVERHEAD} more), the most a request may use; split it"
    )]
    TooLarge {
        /// Where reading stopped (`at episode 3, step 12: `, `CSV line 9: `), or empty.
        at: String,
        /// The limit, in bytes.
        limit: usize,
    },
}

/// Which `count` of a set's `total` episodes a seeded subset keeps: distinct indices, drawn
/// uniformly by a partial Fisher–Yates shuffle on the stream of `seed`, returned in increasing
/// order. `None` when `count` is more than `total`. The first `k` draws do not depend on
/// `count`, so a budget of 10 keeps the episodes a budget of 5 keeps and five more.
pub fn chosen_episodes(total: usize, count: usize, seed: u64) -> Option<Vec<usize>> {
    if count > total {
        return None;
    }
    let mut order: Vec<usize> = (0..total).collect();
    let mut rng = crate::random::Rng::new(seed);
    for i in 0..count {
        let j = i + rng.below(total - i);
        order.swap(i, j);
    }
    order.truncate(count);
    order.sort_unstable();
    Some(order)
}

impl DemonstrationSet {
    /// The set with only the episodes at `indices` (in that order); indices out of range are
    /// skipped.
    pub fn with_episodes(&self, indices: &[usize]) -> DemonstrationSet {
        DemonstrationSet {
            task: self.task,
            name: self.name.clone(),
            source: self.source.clone(),
            episodes: indices.iter().filter_map(|&i| self.episodes.get(i).cloned()).collect(),
        }
    }

    /// The memory this set takes, counted as [`parsed_bytes`] counts it.
    pub fn parsed_bytes(&self) -> usize {
        let width = self.task.state_width();
        self.episodes
            .iter()
            .map(|episode| {
                let rows = episode.states.len().max(episode.actions.len());
                parsed_bytes(rows, width, episode.camera.is_some() || episode.in_view.is_some())
                    .saturating_add(EPISODE_OVERHEAD)
            })
            .fold(0, usize::saturating_add)
    }

    /// A set of `episodes` for a format that records neither name nor source: both come from
    /// the read options.
    pub(crate) fn from_episodes(task: Task, options: &ReadOptions, episodes: Vec<Episode>) -> Self {
        DemonstrationSet {
            task,
            name: options.name.clone().unwrap_or_default(),
            source: options.source.clone().unwrap_or_default(),
            episodes,
        }
    }

    /// Check every rule of docs/data.md; the first violation is returned.
    pub fn validate(&self) -> Result<(), Error> {
        let task = self.task;
        let width = task.state_width();
        let layout = task.state_layout();
        let last_action = task.action_count() - 1;
        if self.episodes.is_empty() {
            return Err(Error::NoEpisodes);
        }
        for (episode_index, episode) in self.episodes.iter().enumerate() {
            if episode.actions.is_empty() {
                return Err(Error::EmptyEpisode { episode: episode_index });
            }
            let states = episode.states.len();
            let actions = episode.actions.len();
            if states != actions && states != actions + 1 {
                return Err(Error::StateCount { episode: episode_index, states, actions });
            }
            for (step, row) in episode.states.iter().enumerate() {
                let at = StepLocation { episode: episode_index, step };
                if row.len() != width {
                    return Err(Error::WrongWidth {
                        at,
                        found: row.len(),
                        expected: width,
                        task,
                        layout: layout_names(layout),
                    });
                }
                check_finite(at, row, layout.iter().map(|v| v.name()))?;
            }
            for (step, &action) in episode.actions.iter().enumerate() {
                if action < 0 || action as u64 > last_action as u64 {
                    let at = StepLocation { episode: episode_index, step };
                    return Err(Error::ActionOutOfRange { at, action, task, last: last_action });
                }
            }
            if let Some(camera) = &episode.camera {
                check_length(episode_index, "camera", camera.len(), states)?;
                for (step, row) in camera.iter().enumerate() {
                    let at = StepLocation { episode: episode_index, step };
                    if row.len() != StateVariable::ALL.len() {
                        return Err(Error::CameraWidth { at, found: row.len() });
                    }
                    check_finite(at, row, StateVariable::ALL.iter().map(|v| v.name()))?;
                }
            }
            if let Some(in_view) = &episode.in_view {
                check_length(episode_index, "in_view", in_view.len(), states)?;
            }
        }
        Ok(())
    }

    /// Total steps over all episodes.
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(Episode::steps).sum()
    }

    /// Summary statistics (docs/method.md §9 metrics over every step that has an action).
    ///
    /// Errors come from the camera rows where the file has them, else from the task's own
    /// layout where it carries the needed variables; a metric neither provides is `None`. Where
    /// the file flags the steps in view, the errors are over the in-view steps only (as the
    /// evaluation's are, [`crate::metrics::ErrorSteps`]).
    pub fn statistics(&self) -> Statistics {
        let layout = self.task.state_layout();
        let position = |variable: StateVariable| layout.iter().position(|v| *v == variable);
        let distance_columns = [
            position(StateVariable::Cx),
            position(StateVariable::Cy),
            position(StateVariable::UgvX),
            position(StateVariable::UgvY),
        ];
        let radius_columns =
            [position(StateVariable::RadiusIdeal), position(StateVariable::RadiusActual)];
        let mut accumulator = MetricsAccumulator::default();
        for episode in &self.episodes {
            for step in 0..episode.steps() {
                let camera = episode.camera.as_ref().and_then(|rows| rows.get(step));
                let state = &episode.states[step];
                let value = |column: Option<usize>| column.and_then(|c| state.get(c).copied());
                let distance = match camera {
                    Some(row) if row.len() == 6 => {
                        Some(metrics::distance_error(row[0], row[1], row[2], row[3]))
                    }
                    _ => match distance_columns.map(value) {
                        [Some(cx), Some(cy), Some(x), Some(y)] => {
                            Some(metrics::distance_error(cx, cy, x, y))
                        }
                        _ => None,
                    },
                };
                let radius = match camera {
                    Some(row) if row.len() == 6 => Some(metrics::radius_error(row[4], row[5])),
                    _ => match radius_columns.map(value) {
                        [Some(ideal), Some(actual)] => Some(metrics::radius_error(ideal, actual)),
                        _ => None,
                    },
                };
                let in_view = episode.in_view.as_ref().and_then(|flags| flags.get(step)).copied();
                // As in the evaluation, a step flagged with a UGV out of view is lost, not an
                // error sample.
                if in_view != Some(false) {
                    if let Some(distance) = distance {
                        accumulator.distance.push(distance);
                    }
                    if let Some(radius) = radius {
                        accumulator.radius.push(radius);
                    }
                }
                if let Some(flag) = in_view {
                    accumulator.push_in_view(flag);
                }
            }
        }
        Statistics {
            task: self.task,
            episodes: self.episodes.len(),
            steps: self.steps(),
            distance_error: accumulator.distance.summary(),
            radius_error: accumulator.radius.summary(),
            in_view_rate: accumulator.in_view_rate(),
        }
    }
}

/// The statistics printed by `abs demo stats --json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Statistics {
    /// The task.
    pub task: Task,
    /// Number of episodes.
    pub episodes: usize,
    /// Number of steps (actions).
    pub steps: usize,
    /// Distance error over the (in-view) steps, px (`None` where the file cannot give it).
    pub distance_error: Option<MeanStd>,
    /// Radius error over steps, px².
    pub radius_error: Option<MeanStd>,
    /// Fraction of steps with all UGVs in view.
    pub in_view_rate: Option<f64>,
}

fn layout_names(layout: &[StateVariable]) -> String {
    layout.iter().map(|v| v.name()).collect::<Vec<_>>().join(", ")
}

fn check_finite<'a>(
    at: StepLocation,
    row: &[f64],
    names: impl Iterator<Item = &'a str>,
) -> Result<(), Error> {
    for (value, name) in row.iter().zip(names) {
        if !value.is_finite() {
            return Err(Error::NotFinite { at, variable: name.to_owned(), value: *value });
        }
    }
    Ok(())
}

fn check_length(
    episode: usize,
    field: &'static str,
    found: usize,
    expected: usize,
) -> Result<(), Error> {
    if found != expected {
        return Err(Error::FieldLength { episode, field, found, expected });
    }
    Ok(())
}

/// Parse a task name, for readers.
pub(crate) fn parse_task(name: &str) -> Result<Task, Error> {
    Ok(Task::from_str(name)?)
}

#[cfg(test)]
mod tests;
