//! The JSON demonstration format of docs/data.md:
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
    episodes: Charged<RawEpisode>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEpisode {
    states: Rows,
    actions: Charged<i64>,
    #[serde(default)]
    camera: Option<Rows>,
    #[serde(default)]
    in_view: Option<Charged<bool>>,
}

std::thread_local! {
    /// The memory the set being read may still take (see [`super::parsed_bytes`]), charged as
    /// each row or value is read, so a document that would take more is refused part-way.
    static MEMORY: std::cell::Cell<usize> = const { std::cell::Cell::new(usize::MAX) };
}

fn charge<E: serde::de::Error>(bytes: usize) -> Result<(), E> {
    MEMORY.with(|left| match left.get().checked_sub(bytes) {
        Some(rest) => {
            left.set(rest);
            Ok(())
        }
        None => Err(E::custom(TOO_LARGE)),
    })
}

/// The message a charge beyond the budget fails with (turned into [`Error::TooLarge`]).
const TOO_LARGE: &str = "the set takes more memory once read than a request may use";

/// State or camera rows, each charged its numbers and its row's own allocation.
struct Rows(Vec<Vec<f64>>);

impl<'de> Deserialize<'de> for Rows {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Rows, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = Rows;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a list of rows of numbers")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Rows, A::Error> {
                let mut rows = Vec::new();
                while let Some(row) = seq.next_element::<Vec<f64>>()? {
                    charge(8 * row.len() + super::ROW_OVERHEAD)?;
                    rows.push(row);
                }
                Ok(Rows(rows))
            }
        }
        deserializer.deserialize_seq(Visitor)
    }
}

/// A list whose every value is charged its size.
struct Charged<T>(Vec<T>);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Charged<T> {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Charged<T>, D::Error> {
        struct Visitor<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> serde::de::Visitor<'de> for Visitor<T> {
            type Value = Charged<T>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a list")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Charged<T>, A::Error> {
                let mut values = Vec::new();
                while let Some(value) = seq.next_element::<T>()? {
                    charge(size_of::<T>())?;
                    values.push(value);
                }
                Ok(Charged(values))
            }
        }
        deserializer.deserialize_seq(Visitor(std::marker::PhantomData))
    }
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
    let limit = options.max_parsed_bytes.unwrap_or(usize::MAX);
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let previous = MEMORY.with(|left| left.replace(limit));
    let parsed: Result<RawSet, _> = serde_path_to_error::deserialize(&mut deserializer);
    MEMORY.with(|left| left.set(previous));
    let raw = parsed.map_err(|error| {
        let location = describe(error.path());
        let message = error.into_inner().to_string();
        if message.starts_with(TOO_LARGE) {
            let at = location.trim_start_matches(" at ").to_owned();
            Error::TooLarge { at: if at.is_empty() { at } else { format!("{at}: ") }, limit }
        } else {
            Error::Json { location, message }
        }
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
            .0
            .into_iter()
            .map(|episode| Episode {
                states: episode.states.0,
                actions: episode.actions.0,
                camera: episode.camera.map(|rows| rows.0),
                in_view: episode.in_view.map(|flags| flags.0),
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
