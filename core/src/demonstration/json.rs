//! The JSON demonstration format of DESIGN.md:
//! `{"format_version": 1, "task", "name", "source", "episodes": [{"states", "actions",
//! "camera"?, "in_view"?}]}`.

use serde::{Deserialize, Serialize};
use serde_path_to_error::{Path, Segment};

use super::{DemonstrationSet, Episode, Error, FORMAT_VERSION, ReadOptions, parse_task};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSet {
    #[serde(default)]
    format_version: Option<u64>,
    task: String,
    #[serde(default)]
    name: Option<String>,
    #[serde(default)]
    source: Option<String>,
    episodes: Vec<RawEpisode>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEpisode {
    states: Vec<Vec<f64>>,
    actions: Vec<i64>,
    #[serde(default)]
    camera: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    in_view: Option<Vec<bool>>,
}

#[derive(Serialize)]
struct WrittenSet<'a> {
    format_version: u32,
    task: &'a str,
    name: &'a str,
    source: &'a str,
    episodes: Vec<WrittenEpisode<'a>>,
}

#[derive(Serialize)]
struct WrittenEpisode<'a> {
    states: &'a [Vec<f64>],
    actions: &'a [i64],
    #[serde(skip_serializing_if = "Option::is_none")]
    camera: Option<&'a [Vec<f64>]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    in_view: Option<&'a [bool]>,
}

/// Parse (but do not validate) a JSON demonstration set.
pub fn read(bytes: &[u8], options: &ReadOptions) -> Result<DemonstrationSet, Error> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let raw: RawSet = serde_path_to_error::deserialize(&mut deserializer).map_err(|error| {
        let location = describe(error.path());
        Error::Json { location, message: error.into_inner().to_string() }
    })?;
    deserializer
        .end()
        .map_err(|error| Error::Json { location: String::new(), message: error.to_string() })?;
    if let Some(found) = raw.format_version
        && found != u64::from(FORMAT_VERSION)
    {
        return Err(Error::UnsupportedVersion { found });
    }
    let task = parse_task(&raw.task)?;
    if let Some(given) = options.task
        && given != task
    {
        return Err(Error::TaskMismatch { file: task, given });
    }
    Ok(DemonstrationSet {
        task,
        name: raw.name.or_else(|| options.name.clone()).unwrap_or_default(),
        source: raw.source.or_else(|| options.source.clone()).unwrap_or_default(),
        episodes: raw
            .episodes
            .into_iter()
            .map(|episode| Episode {
                states: episode.states,
                actions: episode.actions,
                camera: episode.camera,
                in_view: episode.in_view,
            })
            .collect(),
    })
}

/// Serialise a demonstration set as JSON (floats written in their shortest exact form).
pub fn write(set: &DemonstrationSet) -> Result<Vec<u8>, Error> {
    let written = WrittenSet {
        format_version: FORMAT_VERSION,
        task: set.task.name(),
        name: &set.name,
        source: &set.source,
        episodes: set
            .episodes
            .iter()
            .map(|episode| WrittenEpisode {
                states: &episode.states,
                actions: &episode.actions,
                camera: episode.camera.as_deref(),
                in_view: episode.in_view.as_deref(),
            })
            .collect(),
    };
    serde_json::to_vec(&written)
        .map_err(|error| Error::Json { location: String::new(), message: error.to_string() })
}

/// Turn a path like `episodes[2].states[5][1]` into ` at episode 2, step 5 (states, value 1)`.
fn describe(path: &Path) -> String {
    let segments: Vec<&Segment> = path.iter().collect();
    match segments.as_slice() {
        [] => String::new(),
        [Segment::Map { key }, Segment::Seq { index: episode }, rest @ ..] if key == "episodes" => {
            match rest {
                [Segment::Map { key: field }, Segment::Seq { index: step }, more @ ..] => {
                    let value = match more {
                        [Segment::Seq { index }] => format!(", value {index}"),
                        _ => String::new(),
                    };
                    format!(" at episode {episode}, step {step} ({field}{value})")
                }
                [Segment::Map { key: field }] => format!(" at episode {episode} ({field})"),
                _ => format!(" at episode {episode}"),
            }
        }
        _ => format!(" at {path}"),
    }
}
