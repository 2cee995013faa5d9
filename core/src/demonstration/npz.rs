//! NumPy `.npz` demonstrations in the flat layout of the `imitation` library.
//!
//! Arrays: `obs` (rows × state width), `acts` (one per step), and the episode boundaries as
//! `indices` (episode start offsets into `acts`; a leading 0 may be given or left out, as
//! `imitation` does) or as a per-step `terminal` flag array. `obs` holds one row per step, or
//! one more per episode (each episode's final observation, as `imitation` saves them).
//! Optional: `in_view` (one flag per `obs` row) and `camera` (`obs` rows × 6, Table I).
//! The writer emits `imitation`'s layout, which `imitation.data.serialize.load` reads as the
//! same episodes: final observations, `acts`, `infos` (an empty dictionary per step, the one
//! array it pickles), `indices` without the leading 0, and a per-episode `terminal` array
//! (false: episodes end at the horizon, not in a terminal state). imitation needs each
//! episode's final observation: a set without them is written with one row per step, which
//! this reader takes but imitation's does not. The reader ignores `infos` and never unpickles.

use std::io::{Cursor, Read, Write};

use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipArchive, ZipWriter};

use super::npy::{self, Array, ElementType};
use super::{DemonstrationSet, EPISODE_OVERHEAD, Episode, Error, ReadOptions, parsed_bytes};
use crate::task::Task;

/// Largest total of decompressed array bytes accepted (guards against zip bombs): 64 MiB of
/// float64 arrays hold twice the numbers the largest JSON upload (64 MiB of text, at least
/// 18 bytes a number) can, so no set that could be uploaded any other way is refused.
pub const MAX_DECOMPRESSED_BYTES: u64 = 64 * 1024 * 1024;

fn npz_error(message: impl Into<String>) -> Error {
    Error::Npz(message.into())
}

struct Archive {
    zip: ZipArchive<Cursor<Vec<u8>>>,
    budget: u64,
    /// Memory the decoded arrays may still take (8 bytes a number).
    memory: usize,
    limit: usize,
}

impl Archive {
    /// Decode an array whose values, with `row_cost` bytes more for each of its rows (what its
    /// rows will cost as episodes), fit in the memory left.
    fn array(&mut self, name: &str, row_cost: usize) -> Result<Option<Array>, Error> {
        let entry = format!("{name}.npy");
        let mut file = match self.zip.by_name(&entry) {
            Ok(file) => file,
            Err(zip::result::ZipError::FileNotFound) => return Ok(None),
            Err(error) => return Err(npz_error(format!("cannot read {entry}: {error}"))),
        };
        let mut bytes = Vec::new();
        let read = file
            .by_ref()
            .take(self.budget + 1)
            .read_to_end(&mut bytes)
            .map_err(|error| npz_error(format!("cannot read {entry}: {error}")))?;
        if read as u64 > self.budget {
            return Err(npz_error(format!(
                "the arrays decompress to more than {MAX_DECOMPRESSED_BYTES} bytes"
            )));
        }
        self.budget -= read as u64;
        let array =
            npy::read_within(&bytes, self.memory, row_cost).map_err(|error| match error {
                npy::Decoded::TooLarge { .. } => {
                    Error::TooLarge { at: format!("NPZ {entry}: "), limit: self.limit }
                }
                npy::Decoded::Invalid(message) => npz_error(format!("{entry}: {message}")),
            })?;
        self.memory -= array.values.len() * 8;
        Ok(Some(array))
    }
}

fn integers(name: &str, array: &Array) -> Result<Vec<i64>, Error> {
    if array.shape.len() != 1 && !(array.shape.len() == 2 && array.shape[1] == 1) {
        return Err(npz_error(format!(
            "{name} must be one-dimensional, its shape is {:?}",
            array.shape
        )));
    }
    if matches!(array.element, ElementType::Float(_)) {
        // Accept floats holding whole numbers (some tools save actions as floats).
        if let Some(position) = array.values.iter().position(|v| v.fract() != 0.0 || !v.is_finite())
        {
            return Err(npz_error(format!(
                "{name}[{position}] is {}, not a whole number",
                array.values[position]
            )));
        }
    }
    Ok(array.values.iter().map(|v| *v as i64).collect())
}

/// Parse (but do not validate) an NPZ demonstration set.
pub fn read(bytes: &[u8], task: Task, options: &ReadOptions) -> Result<DemonstrationSet, Error> {
    let zip = ZipArchive::new(Cursor::new(bytes.to_vec()))
        .map_err(|error| npz_error(format!("not a valid zip archive: {error}")))?;
    let limit = options.max_parsed_bytes.unwrap_or(usize::MAX);
    let mut archive = Archive { zip, budget: MAX_DECOMPRESSED_BYTES, memory: limit, limit };
    let width = task.state_width();
    // Each obs row becomes a state row (and acts an action each); a camera row, a camera row.
    let obs = archive
        .array("obs", parsed_bytes(1, width, false))?
        .ok_or_else(|| npz_error("missing the obs array"))?;
    let acts = archive.array("acts", 8)?.ok_or_else(|| npz_error("missing the acts array"))?;
    let indices = archive.array("indices", 8)?;
    let terminal = archive.array("terminal", 8)?;
    let in_view = archive.array("in_view", 1)?;
    let camera = archive.array("camera", 8 * 6 + super::ROW_OVERHEAD)?;

    if obs.shape.len() != 2 || obs.shape[1] != width {
        return Err(npz_error(format!(
            "obs has shape {:?}, but {task} states need shape (rows, {width})",
            obs.shape
        )));
    }
    let actions = integers("acts", &acts)?;
    let steps = actions.len();

    // Episode start offsets into `acts`.
    let mut starts = vec![0usize];
    match (&indices, &terminal) {
        (Some(indices), _) => {
            for (position, &start) in integers("indices", indices)?.iter().enumerate() {
                if position == 0 && start == 0 {
                    continue;
                }
                let previous = *starts.last().unwrap_or(&0);
                if start <= previous as i64 || start >= steps as i64 {
                    return Err(npz_error(format!(
                        "indices[{position}] is {start}: episode starts must increase and stay below the {steps} steps of acts"
                    )));
                }
                starts.push(start as usize);
            }
        }
        (None, Some(terminal)) => {
            let flags = integers("terminal", terminal)?;
            if flags.len() != steps {
                return Err(npz_error(format!(
                    "terminal has {} flags but acts has {steps} steps; without indices, terminal needs one flag per step",
                    flags.len()
                )));
            }
            for (step, flag) in flags.iter().enumerate() {
                if *flag != 0 && step + 1 < steps {
                    starts.push(step + 1);
                }
            }
        }
        (None, None) => {
            return Err(npz_error(
                "no episode boundaries: expected an indices array (episode start offsets) or a terminal array",
            ));
        }
    }
    let episode_count = starts.len();
    let rows = obs.shape[0];
    let with_final = if rows == steps {
        false
    } else if rows == steps + episode_count {
        true
    } else {
        return Err(npz_error(format!(
            "obs has {rows} rows for {steps} steps in {episode_count} episodes; expected {steps} (one per step) or {} (with each episode's final observation)",
            steps + episode_count
        )));
    };
    let check_rows = |name: &str, found: usize| -> Result<(), Error> {
        if found == rows {
            Ok(())
        } else {
            Err(npz_error(format!("{name} has {found} rows, but obs has {rows}")))
        }
    };
    if let Some(array) = &in_view {
        check_rows("in_view", array.values.len())?;
    }
    if let Some(array) = &camera {
        if array.shape.len() != 2 || array.shape[1] != 6 {
            return Err(npz_error(format!(
                "camera has shape {:?}, but it needs shape (rows, 6)",
                array.shape
            )));
        }
        check_rows("camera", array.shape[0])?;
    }

    // The episodes' rows come on top of the decoded arrays.
    let rows_cost = parsed_bytes(rows, width, camera.is_some() || in_view.is_some())
        .saturating_add(episode_count.saturating_mul(EPISODE_OVERHEAD));
    if rows_cost > archive.memory {
        return Err(Error::TooLarge { at: "NPZ: ".into(), limit });
    }
    let mut episodes = Vec::with_capacity(episode_count);
    for (index, &start) in starts.iter().enumerate() {
        let end = starts.get(index + 1).copied().unwrap_or(steps);
        let row_start = if with_final { start + index } else { start };
        let row_end = if with_final { end + index + 1 } else { end };
        let slice_rows = |values: &[f64], columns: usize| -> Vec<Vec<f64>> {
            values[row_start * columns..row_end * columns]
                .chunks_exact(columns)
                .map(<[f64]>::to_vec)
                .collect()
        };
        episodes.push(Episode {
            states: slice_rows(&obs.values, width),
            actions: actions[start..end].to_vec(),
            camera: camera.as_ref().map(|array| slice_rows(&array.values, 6)),
            in_view: in_view
                .as_ref()
                .map(|array| array.values[row_start..row_end].iter().map(|v| *v != 0.0).collect()),
        });
    }
    Ok(DemonstrationSet::from_episodes(task, options, episodes))
}

/// Serialise a validated set in `imitation`'s layout.
pub fn write(set: &DemonstrationSet) -> Result<Vec<u8>, Error> {
    // Final observations are kept only if every episode has one (the layout can't mix).
    let with_final = set.episodes.iter().all(|e| e.states.len() == e.actions.len() + 1);
    let rows_of = |episode: &Episode| episode.actions.len() + usize::from(with_final);
    let mut obs = Vec::new();
    let mut acts = Vec::new();
    let mut indices = Vec::new();
    let mut camera = Vec::new();
    let mut in_view = Vec::new();
    let has_camera = set.episodes.iter().all(|e| e.camera.is_some());
    let has_in_view = set.episodes.iter().all(|e| e.in_view.is_some());
    for (index, episode) in set.episodes.iter().enumerate() {
        if index > 0 {
            indices.push(acts.len() as i64);
        }
        let rows = rows_of(episode);
        obs.extend(episode.states[..rows].iter().flatten());
        acts.extend_from_slice(&episode.actions);
        if let (true, Some(rows_camera)) = (has_camera, &episode.camera) {
            camera.extend(rows_camera[..rows].iter().flatten());
        }
        if let (true, Some(flags)) = (has_in_view, &episode.in_view) {
            in_view.extend_from_slice(&flags[..rows]);
        }
    }
    let row_count = obs.len() / set.task.state_width();
    let mut arrays = vec![
        ("obs", npy::write_f64(&[row_count, set.task.state_width()], &obs)),
        ("acts", npy::write_i64(&[acts.len()], &acts)),
        ("infos", npy::write_empty_dicts(acts.len())),
        ("indices", npy::write_i64(&[indices.len()], &indices)),
        ("terminal", npy::write_bool(&[set.episodes.len()], &vec![false; set.episodes.len()])),
    ];
    if has_camera {
        arrays.push(("camera", npy::write_f64(&[row_count, 6], &camera)));
    }
    if has_in_view {
        arrays.push(("in_view", npy::write_bool(&[row_count], &in_view)));
    }
    let mut writer = ZipWriter::new(Cursor::new(Vec::new()));
    let options = SimpleFileOptions::default().compression_method(CompressionMethod::Deflated);
    for (name, bytes) in arrays {
        writer
            .start_file(format!("{name}.npy"), options)
            .and_then(|()| writer.write_all(&bytes).map_err(Into::into))
            .map_err(|error| npz_error(format!("cannot write {name}.npy: {error}")))?;
    }
    let cursor = writer.finish().map_err(|error| npz_error(format!("cannot finish: {error}")))?;
    Ok(cursor.into_inner())
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use super::*;

    #[test]
    fn an_archive_that_decompresses_beyond_the_bound_is_refused_without_reading_it_all() {
        let mut zip = ZipWriter::new(Cursor::new(Vec::new()));
        let options = SimpleFileOptions::default().compression_method(CompressionMethod::Deflated);
        zip.start_file("obs.npy", options).unwrap();
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..=(MAX_DECOMPRESSED_BYTES >> 20) {
            zip.write_all(&zeros).unwrap();
        }
        let bytes = zip.finish().unwrap().into_inner();
        assert!(bytes.len() < 1 << 20, "a bomb: {} bytes compressed", bytes.len());
        let error = read(&bytes, Task::Climb, &ReadOptions::default()).unwrap_err();
        assert!(error.to_string().contains("decompress to more than"), "{error}");
    }
}
