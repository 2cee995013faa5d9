//! Demonstration sets in the dataset formats of the field's Python tools, written here without
//! Python: **imitation**'s current format (a Hugging Face `datasets` directory, what
//! `imitation.data.serialize.load` reads) and a **Minari** 0.5 dataset (Arrow storage, whose
//! `recover_environment()` is the task's registered `abs_uav` environment).
//!
//! Both are directories. A [`Dataset`] holds their files in memory; `abs demo convert` writes
//! them under a directory ([`Dataset::write_into`]). The REST download sends them as one tar
//! archive written as the client reads it ([`TarFiles`]): Minari's files, one pair per
//! episode, are made one episode at a time ([`minari_into`]), so a set of many short episodes
//! is never held as an archive.
//!
//! Both formats need each episode's final observation (as many states as actions plus one), and
//! neither records a reward the files do not have: imitation's trajectories are `Trajectory`s
//! (no `rews`), Minari's rewards are 0 (its description says so). An episode whose last state
//! has a UGV out of view ended by losing it: `terminal` (imitation), terminated (Minari);
//! otherwise it reached the horizon: not terminal, truncated.

use std::path::Path;
use std::sync::Arc;

use abs_core::demonstration::DemonstrationSet;
use abs_core::sim::WorldConfig;
use abs_core::task::Task;
use anyhow::{Context as _, Result, bail};
use arrow_array::builder::{
    BooleanBuilder, Float64Builder, Int64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float64Array, Int64Array, RecordBatch,
};
use arrow_schema::{DataType, Field, Schema};
use serde_json::{Value, json};
use sha2::{Digest as _, Sha256};

/// The format version Minari records in the datasets it writes; every Minari 0.5 release
/// reads it.
pub const MINARI_VERSION: &str = "0.5.3";

/// The longest dataset id accepted.
pub const MAX_DATASET_ID: usize = 100;

/// A dataset's files: paths relative to its root, with `/` between components, and contents.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// The files, in the order they are written.
    pub files: Vec<(String, Vec<u8>)>,
    /// The directory under the root that the dataset owns (refused if it exists already).
    pub owned: String,
}

/// The Gymnasium id `abs_uav` registers for `task`.
pub fn gymnasium_id(task: Task) -> &'static str {
    match task {
        Task::FixedAltitude => "abs/FixedAltitude-v0",
        Task::Climb => "abs/Climb-v0",
        Task::Descend => "abs/Descend-v0",
        Task::Combined => "abs/Combined-v0",
    }
}

/// The Minari dataset id used when none is given: `abs/<task>-v0`.
pub fn default_dataset_id(task: Task) -> String {
    format!("abs/{task}-v0")
}

/// Check a Minari dataset id: `[namespace/]name-vN`, each part letters, digits, `_` and `-`,
/// at most [`MAX_DATASET_ID`] characters.
pub fn check_dataset_id(id: &str) -> Result<()> {
    if id.is_empty() || id.len() > MAX_DATASET_ID {
        bail!("dataset id: 1 to {MAX_DATASET_ID} characters, got {}", id.len());
    }
    let parts: Vec<&str> = id.split('/').collect();
    let part_ok = |p: &str| {
        !p.is_empty()
            && !p.starts_with(['.', '-'])
            && p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    };
    let versioned =
        parts.last().and_then(|name| name.rsplit_once("-v")).is_some_and(|(stem, v)| {
            !stem.is_empty() && !v.is_empty() && v.chars().all(|c| c.is_ascii_digit())
        });
    if parts.len() > 2 || !parts.iter().all(|p| part_ok(p)) || !versioned {
        bail!(
            "dataset id: `[namespace/]name-vN` (letters, digits, `_` and `-`; e.g. `abs/climb-v0`), \
             got {id:?}"
        );
    }
    Ok(())
}

/// Whether each episode ended by losing a UGV, after checking that every episode has its
/// final observation.
fn endings(set: &DemonstrationSet) -> Result<Vec<bool>> {
    set.validate()?;
    set.episodes
        .iter()
        .enumerate()
        .map(|(index, episode)| {
            if episode.states.len() != episode.actions.len() + 1 {
                bail!(
                    "episodes[{index}]: {} states for {} actions; imitation and Minari need each \
                     episode's final observation (sets made by `abs demo generate` or flown in the \
                     browser have it)",
                    episode.states.len(),
                    episode.actions.len()
                );
            }
            Ok(episode.in_view.as_ref().and_then(|flags| flags.last()) == Some(&false))
        })
        .collect()
}

/// The set in imitation's current format: one Arrow stream of one row per episode (`obs`,
/// `acts`, `infos`, `terminal`), `dataset_info.json` and `state.json`, as
/// `datasets.Dataset.save_to_disk` writes them.
pub fn imitation(set: &DemonstrationSet) -> Result<Dataset> {
    let lost = endings(set)?;
    let mut obs = ListBuilder::new(ListBuilder::new(Float64Builder::new()));
    let mut acts = ListBuilder::new(Int64Builder::new());
    let mut infos = ListBuilder::new(StringBuilder::new());
    let mut terminal = BooleanBuilder::new();
    for (episode, lost) in set.episodes.iter().zip(&lost) {
        for state in &episode.states {
            obs.values().values().append_slice(state);
            obs.values().append(true);
        }
        obs.append(true);
        acts.values().append_slice(&episode.actions);
        acts.append(true);
        for _ in &episode.actions {
            infos.values().append_value("{}");
        }
        infos.append(true);
        terminal.append_value(*lost);
    }
    let columns: Vec<ArrayRef> = vec![
        Arc::new(obs.finish()),
        Arc::new(acts.finish()),
        Arc::new(infos.finish()),
        Arc::new(terminal.finish()),
    ];
    let features = json!({
        "obs": sequence(sequence(value("float64"))),
        "acts": sequence(value("int64")),
        "infos": sequence(value("string")),
        "terminal": value("bool"),
    });
    let fields: Vec<Field> = ["obs", "acts", "infos", "terminal"]
        .iter()
        .zip(&columns)
        .map(|(name, column)| Field::new(*name, column.data_type().clone(), true))
        .collect();
    let metadata =
        [("huggingface".to_owned(), json!({"info": {"features": features}}).to_string())];
    let schema = Arc::new(Schema::new(fields).with_metadata(metadata.into_iter().collect()));
    let batch = RecordBatch::try_new(schema.clone(), columns)?;
    let mut data = Vec::new();
    {
        let mut writer = arrow_ipc::writer::StreamWriter::try_new(&mut data, &schema)?;
        writer.write(&batch)?;
        writer.finish()?;
    }
    let data_file = "data-00000-of-00001.arrow";
    let info = json!({
        "citation": "",
        "description": format!(
            "{}: {} {} demonstrations ({}), exported by abs",
            set.name,
            set.episodes.len(),
            set.task,
            set.source
        ),
        "features": features,
        "homepage": "",
        "license": "",
    });
    let fingerprint: String =
        Sha256::digest(&data).iter().take(8).map(|byte| format!("{byte:02x}")).collect();
    let state = json!({
        "_data_files": [{"filename": data_file}],
        "_fingerprint": fingerprint,
        "_format_columns": null,
        "_format_kwargs": {},
        "_format_type": null,
        "_output_all_columns": false,
        "_split": null,
    });
    Ok(Dataset {
        files: vec![
            (data_file.to_owned(), data),
            ("dataset_info.json".to_owned(), pretty(&info)?),
            ("state.json".to_owned(), pretty(&state)?),
        ],
        owned: String::new(),
    })
}

/// `datasets`' `Sequence` feature: read by every `datasets` release (4.x calls it `List` and
/// still reads this name).
fn sequence(feature: Value) -> Value {
    json!({"feature": feature, "_type": "Sequence"})
}

fn value(dtype: &str) -> Value {
    json!({"dtype": dtype, "_type": "Value"})
}

fn pretty(value: &Value) -> Result<Vec<u8>> {
    Ok(serde_json::to_vec_pretty(value)?)
}

/// The set as the Minari 0.5 dataset `dataset_id` (Arrow storage), laid out as Minari's data
/// directory (`MINARI_DATASETS_PATH`) holds it: `<id>/data/metadata.json`, and per episode
/// `<id>/data/<i>/part-0.arrow` and `<id>/data/<i>/metadata.json`, with the namespace's
/// `namespace_metadata.json`.
pub fn minari(set: &DemonstrationSet, dataset_id: &str) -> Result<Dataset> {
    let mut files = Vec::new();
    minari_into(set, dataset_id, &mut files)?;
    Ok(Dataset { files, owned: dataset_id.to_owned() })
}

/// Check that `set` can be written as the Minari dataset `dataset_id` (the id, every
/// episode's final observation), before any file is made.
pub fn check_minari(set: &DemonstrationSet, dataset_id: &str) -> Result<()> {
    check_dataset_id(dataset_id)?;
    endings(set).map(drop)
}

/// [`minari`], each file handed to `out` as soon as it is made, so a set of many episodes is
/// never held as files all at once.
pub fn minari_into(set: &DemonstrationSet, dataset_id: &str, out: &mut dyn Files) -> Result<()> {
    check_dataset_id(dataset_id)?;
    let lost = endings(set)?;
    let width = set.task.state_layout().len();
    let row_type = Arc::new(Field::new("item", DataType::Float64, true));
    let data = format!("{dataset_id}/data");
    let mut total_steps = 0usize;
    let mut bytes = 0usize;
    for (index, (episode, lost)) in set.episodes.iter().zip(&lost).enumerate() {
        let steps = episode.actions.len();
        let rows = steps + 1;
        let flat: Vec<f64> = episode.states.iter().flatten().copied().collect();
        let width_i32 = i32::try_from(width).context("state width")?;
        let observations = FixedSizeListArray::try_new(
            row_type.clone(),
            width_i32,
            Arc::new(Float64Array::from(flat)),
            None,
        )?;
        // Minari pads every per-step column to the observations' length.
        let mut actions = episode.actions.clone();
        actions.push(0);
        let flag = |last: bool| -> BooleanArray {
            (0..rows).map(|step| Some(step + 1 == steps && last)).collect()
        };
        let columns: Vec<(&str, ArrayRef)> = vec![
            ("observations", Arc::new(observations)),
            ("actions", Arc::new(Int64Array::from(actions))),
            ("rewards", Arc::new(Float64Array::from(vec![0.0; rows]))),
            ("terminations", Arc::new(flag(*lost))),
            ("truncations", Arc::new(flag(!*lost))),
        ];
        let batch = RecordBatch::try_from_iter_with_nullable(
            columns.into_iter().map(|(name, column)| (name, column, true)),
        )?;
        let mut part = Vec::new();
        {
            let mut writer = arrow_ipc::writer::FileWriter::try_new(&mut part, &batch.schema())?;
            writer.write(&batch)?;
            writer.finish()?;
        }
        let metadata = serde_json::to_vec(&json!({"id": index, "total_steps": steps}))?;
        bytes += part.len() + metadata.len();
        total_steps += steps;
        out.file(&format!("{data}/{index}/part-0.arrow"), &part)?;
        out.file(&format!("{data}/{index}/metadata.json"), &metadata)?;
    }
    let (low, high) = abs_core::environment::observation_bounds(set.task, &WorldConfig::default());
    let observation_space = json!({
        "type": "Box", "dtype": "float64", "shape": [width], "low": low, "high": high,
    });
    let action_space = json!({
        "type": "Discrete", "dtype": "int64", "start": 0, "n": set.task.action_count(),
    });
    let env_spec = json!({
        "id": gymnasium_id(set.task),
        "entry_point": "abs_uav.envs:AbsEnv",
        "reward_threshold": null,
        "nondeterministic": false,
        "max_episode_steps": set.task.horizon(),
        "order_enforce": true,
        "disable_env_checker": false,
        "kwargs": {"task": set.task.to_string()},
        "additional_wrappers": [],
        "vector_entry_point": null,
    });
    let metadata = json!({
        "total_episodes": set.episodes.len(),
        "total_steps": total_steps,
        "data_format": "arrow",
        "observation_space": observation_space.to_string(),
        "action_space": action_space.to_string(),
        "env_spec": env_spec.to_string(),
        "dataset_id": dataset_id,
        "algorithm_name": format!("ABS demonstrations ({})", set.source),
        "description": format!(
            "{}: {} {} demonstrations exported by abs; rewards are not recorded in \
             demonstrations and are stored as 0 (recover_environment() gives the environment \
             with the true reward)",
            set.name,
            set.episodes.len(),
            set.task
        ),
        "minari_version": MINARI_VERSION,
        "dataset_size": (bytes as f64 / 1e5).round() / 10.0,
    });
    out.file(&format!("{data}/metadata.json"), &serde_json::to_vec(&metadata)?)?;
    if let Some((namespace, _)) = dataset_id.rsplit_once('/') {
        out.file(&format!("{namespace}/namespace_metadata.json"), b"{}")?;
    }
    Ok(())
}

/// Where a dataset's files go, one at a time and in order: kept in memory (a `Vec`, as
/// [`Dataset`] holds them) or written into a tar archive as they come ([`TarFiles`]).
pub trait Files {
    /// Take the file at `path` (relative, `/` between components).
    fn file(&mut self, path: &str, bytes: &[u8]) -> Result<()>;
}

impl Files for Vec<(String, Vec<u8>)> {
    fn file(&mut self, path: &str, bytes: &[u8]) -> Result<()> {
        self.push((path.to_owned(), bytes.to_vec()));
        Ok(())
    }
}

/// Files written into a POSIX tar archive on `W` as they come, each path under `top/` when
/// `top` is not empty; [`TarFiles::finish`] ends the archive.
pub struct TarFiles<W: std::io::Write> {
    builder: tar::Builder<W>,
    top: String,
}

impl<W: std::io::Write> TarFiles<W> {
    /// An archive on `writer`.
    pub fn new(writer: W, top: &str) -> TarFiles<W> {
        let mut builder = tar::Builder::new(writer);
        builder.mode(tar::HeaderMode::Deterministic);
        TarFiles { builder, top: top.to_owned() }
    }

    /// End the archive and give back the writer.
    pub fn finish(self) -> Result<W> {
        Ok(self.builder.into_inner()?)
    }
}

impl<W: std::io::Write> Files for TarFiles<W> {
    fn file(&mut self, path: &str, bytes: &[u8]) -> Result<()> {
        let name =
            if self.top.is_empty() { path.to_owned() } else { format!("{}/{path}", self.top) };
        let mut header = tar::Header::new_ustar();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        self.builder.append_data(&mut header, &name, bytes)?;
        Ok(())
    }
}

impl Dataset {
    /// Write the files under `root` (created if missing). The directory the dataset owns must
    /// not exist yet (for imitation's format, `root` itself must be empty or missing); files it
    /// shares with other datasets (a Minari namespace's metadata) are kept where they exist.
    /// Files are written into a sibling temporary directory first and moved into place, so a
    /// failure leaves nothing half-written.
    pub fn write_into(&self, root: &Path) -> Result<()> {
        let target =
            if self.owned.is_empty() { root.to_path_buf() } else { root.join(&self.owned) };
        if target.exists()
            && (!target.is_dir()
                || std::fs::read_dir(&target)
                    .with_context(|| format!("cannot read {}", target.display()))?
                    .next()
                    .is_some())
        {
            bail!("{} exists already and is not an empty directory", target.display());
        }
        // The dataset's own files, relative to `target`; the rest (shared) relative to `root`.
        let prefix = if self.owned.is_empty() { String::new() } else { format!("{}/", self.owned) };
        let (own, shared): (Vec<_>, Vec<_>) =
            self.files.iter().partition(|(path, _)| path.starts_with(&prefix));
        let parent =
            target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let staging = parent.join(format!(".{name}.{}.tmp", std::process::id()));
        let result = (|| -> Result<()> {
            for (path, bytes) in &own {
                write_file(&staging.join(&path[prefix.len()..]), bytes)?;
            }
            if target.exists() {
                std::fs::remove_dir(&target)
                    .with_context(|| format!("cannot replace {}", target.display()))?;
            }
            std::fs::rename(&staging, &target)
                .with_context(|| format!("cannot move {} into place", target.display()))
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&staging);
        }
        result?;
        for (path, bytes) in shared {
            let file = root.join(path);
            if !file.exists() {
                write_file(&file, bytes)?;
            }
        }
        Ok(())
    }

    /// The files as one POSIX tar archive, each path under `top/` when `top` is not empty (as
    /// [`TarFiles`] writes them while they are made).
    #[cfg(test)]
    pub fn tar(&self, top: &str) -> Result<Vec<u8>> {
        let mut archive = TarFiles::new(Vec::new(), top);
        self.write_to(&mut archive)?;
        archive.finish()
    }

    /// Hand every file to `out`, in order.
    pub fn write_to(&self, out: &mut dyn Files) -> Result<()> {
        for (path, bytes) in &self.files {
            out.file(path, bytes)?;
        }
        Ok(())
    }
}

/// Write `bytes` to `file`, making its directory first.
fn write_file(file: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(directory) = file.parent() {
        std::fs::create_dir_all(directory)
            .with_context(|| format!("cannot create {}", directory.display()))?;
    }
    std::fs::write(file, bytes).with_context(|| format!("cannot write {}", file.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use abs_core::demonstration::Episode;
    use arrow_array::Array as _;
    use arrow_array::cast::AsArray as _;
    use arrow_array::types::{Float64Type, Int64Type};

    fn set(task: Task, lost_last: bool) -> DemonstrationSet {
        let width = task.state_layout().len();
        let episode = |steps: usize, offset: f64, lost: bool| {
            let states: Vec<Vec<f64>> = (0..=steps)
                .map(|t| (0..width).map(|j| offset + t as f64 + j as f64 / 10.0).collect())
                .collect();
            let mut in_view = vec![true; steps + 1];
            in_view[steps] = !lost;
            Episode {
                states,
                actions: (0..steps).map(|t| (t % task.action_count()) as i64).collect(),
                camera: None,
                in_view: Some(in_view),
            }
        };
        DemonstrationSet {
            task,
            name: "a set".to_owned(),
            source: "test".to_owned(),
            episodes: vec![episode(3, 100.0, false), episode(2, 200.0, lost_last)],
        }
    }

    #[test]
    fn dataset_ids_are_minaris_shape_and_nothing_that_leaves_the_directory() {
        for good in ["abs/climb-v0", "climb-v12", "a_b/c-d-v3"] {
            assert!(check_dataset_id(good).is_ok(), "{good}");
        }
        for bad in [
            "",
            "climb",
            "abs/climb-vx",
            "../climb-v0",
            "a/b/c-v0",
            "abs/-v0",
            "/climb-v0",
            "a b-v0",
        ] {
            assert!(check_dataset_id(bad).is_err(), "{bad:?}");
        }
        assert!(check_dataset_id(&format!("{}-v0", "a".repeat(MAX_DATASET_ID))).is_err());
    }

    #[test]
    fn the_imitation_stream_holds_one_row_per_episode_with_its_final_observation() {
        let set = set(Task::Climb, true);
        let dataset = imitation(&set).expect("writes");
        let names: Vec<&str> = dataset.files.iter().map(|(name, _)| name.as_str()).collect();
        assert_eq!(names, ["data-00000-of-00001.arrow", "dataset_info.json", "state.json"]);
        let reader = arrow_ipc::reader::StreamReader::try_new(dataset.files[0].1.as_slice(), None)
            .expect("a stream");
        let batches: Vec<RecordBatch> = reader.map(|b| b.expect("a batch")).collect();
        assert_eq!(batches.len(), 1);
        let batch = &batches[0];
        assert_eq!(batch.num_rows(), 2);
        let obs = batch.column(0).as_list::<i32>();
        let second = obs.value(1);
        let rows = second.as_list::<i32>();
        assert_eq!(rows.len(), 3, "two steps and the final observation");
        assert_eq!(
            rows.value(2).as_primitive::<Float64Type>().values().to_vec(),
            set.episodes[1].states[2]
        );
        let acts = batch.column(1).as_list::<i32>();
        assert_eq!(
            acts.value(0).as_primitive::<Int64Type>().values().to_vec(),
            set.episodes[0].actions
        );
        let terminal = batch.column(3).as_boolean();
        assert_eq!((terminal.value(0), terminal.value(1)), (false, true));
        let metadata = batch.schema().metadata()["huggingface"].clone();
        let info: Value = serde_json::from_slice(&dataset.files[1].1).expect("json");
        assert_eq!(
            serde_json::from_str::<Value>(&metadata).expect("json")["info"]["features"],
            info["features"]
        );
    }

    #[test]
    fn a_minari_episode_pads_its_steps_to_the_observations_and_ends_as_it_ended() {
        let set = set(Task::Combined, true);
        let dataset = minari(&set, "abs/test-v1").expect("writes");
        let part = &dataset
            .files
            .iter()
            .find(|(n, _)| n == "abs/test-v1/data/1/part-0.arrow")
            .expect("episode 1")
            .1;
        let reader = arrow_ipc::reader::FileReader::try_new(std::io::Cursor::new(part), None)
            .expect("a file");
        let batch = reader.into_iter().next().expect("one batch").expect("reads");
        assert_eq!(batch.num_rows(), 3);
        let terminations = batch.column_by_name("terminations").expect("column").as_boolean();
        let truncations = batch.column_by_name("truncations").expect("column").as_boolean();
        assert_eq!((0..3).map(|i| terminations.value(i)).collect::<Vec<_>>(), [false, true, false]);
        assert!((0..3).all(|i| !truncations.value(i)));
        let metadata: Value = serde_json::from_slice(
            &dataset
                .files
                .iter()
                .find(|(n, _)| n == "abs/test-v1/data/metadata.json")
                .expect("metadata")
                .1,
        )
        .expect("json");
        assert_eq!(metadata["total_steps"], json!(5));
        assert_eq!(metadata["total_episodes"], json!(2));
        let spec: Value =
            serde_json::from_str(metadata["env_spec"].as_str().expect("a string")).expect("json");
        assert_eq!(spec["id"], json!("abs/Combined-v0"));
        assert_eq!(spec["max_episode_steps"], json!(Task::Combined.horizon()));
        assert!(dataset.files.iter().any(|(n, _)| n == "abs/namespace_metadata.json"));
    }

    #[test]
    fn a_streamed_minari_archive_is_the_archive_built_whole_byte_for_byte() {
        let set = set(Task::Combined, true);
        let whole = minari(&set, "abs/test-v1").expect("writes").tar("").expect("tars");
        let mut streamed = TarFiles::new(Vec::new(), "");
        minari_into(&set, "abs/test-v1", &mut streamed).expect("writes");
        assert_eq!(streamed.finish().expect("ends"), whole);
        let names: Vec<String> = tar::Archive::new(whole.as_slice())
            .entries()
            .expect("reads")
            .map(|e| e.expect("entry").path().expect("path").to_string_lossy().into_owned())
            .collect();
        assert!(names.contains(&"abs/test-v1/data/1/part-0.arrow".to_owned()), "{names:?}");
    }

    #[test]
    fn an_episode_without_its_final_observation_is_refused_by_name() {
        let mut set = set(Task::Climb, false);
        set.episodes[1].states.pop();
        set.episodes[1].in_view = None;
        let error = imitation(&set).expect_err("refused").to_string();
        assert!(error.contains("episodes[1]") && error.contains("final observation"), "{error}");
        assert!(minari(&set, "abs/x-v0").is_err());
    }

    #[test]
    fn a_dataset_is_written_whole_or_not_at_all_and_never_over_a_directory_in_use() {
        let root = std::env::temp_dir().join(format!("abs-datasets-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let dataset = minari(&set(Task::Climb, false), "abs/climb-v0").expect("writes");
        dataset.write_into(&root).expect("writes");
        assert!(root.join("abs/climb-v0/data/0/part-0.arrow").is_file());
        assert!(root.join("abs/namespace_metadata.json").is_file());
        let error = dataset.write_into(&root).expect_err("the dataset exists").to_string();
        assert!(error.contains("exists already"), "{error}");
        let other = minari(&set(Task::Climb, false), "abs/climb-v1").expect("writes");
        other.write_into(&root).expect("a second dataset in the namespace");
        let leftovers: Vec<_> = std::fs::read_dir(root.join("abs"))
            .expect("reads")
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty());
        let archive = other.tar("").expect("packs");
        // Written as it is made, the archive is the same, byte for byte.
        let mut streamed = TarFiles::new(Vec::new(), "");
        minari_into(&set(Task::Climb, false), "abs/climb-v1", &mut streamed).expect("streams");
        assert_eq!(streamed.finish().expect("ends"), archive);
        let mut names: Vec<String> = tar::Archive::new(archive.as_slice())
            .entries()
            .expect("entries")
            .map(|e| e.expect("entry").path().expect("path").display().to_string())
            .collect();
        names.sort();
        assert!(names.contains(&"abs/climb-v1/data/metadata.json".to_owned()), "{names:?}");
        std::fs::remove_dir_all(&root).expect("cleans up");
    }
}
