//! Tests of the demonstration formats: round trips, one test per validation rule with its
//! error text, and property tests that no input makes a reader panic.

use proptest::prelude::*;

use super::*;
use crate::demonstrator::{GenerateOptions, generate};

/// A small generated set per task, made once for the whole test binary.
fn small_set(task: Task) -> DemonstrationSet {
    static SETS: std::sync::OnceLock<Vec<DemonstrationSet>> = std::sync::OnceLock::new();
    let sets = SETS.get_or_init(|| Task::ALL.into_iter().map(make_small_set).collect());
    sets[Task::ALL.iter().position(|t| *t == task).unwrap()].clone()
}

fn make_small_set(task: Task) -> DemonstrationSet {
    let mut options = GenerateOptions::new(task, 3, 11);
    options.threads = 1;
    let mut set = generate(&options);
    // Keep the files small: the first few steps of each episode, with final observations.
    for episode in &mut set.episodes {
        episode.actions.truncate(5);
        episode.states.truncate(6);
        episode.camera.as_mut().unwrap().truncate(6);
        episode.in_view.as_mut().unwrap().truncate(6);
    }
    set
}

fn options(task: Task) -> ReadOptions {
    ReadOptions { task: Some(task), ..ReadOptions::default() }
}

fn read_json(text: &str) -> Result<DemonstrationSet, Error> {
    read(Format::Json, text.as_bytes(), &ReadOptions::default())
}

fn message(result: Result<DemonstrationSet, Error>) -> String {
    result.expect_err("the input should have been rejected").to_string()
}

#[test]
fn every_format_round_trips_exactly() {
    for task in Task::ALL {
        let set = small_set(task);
        for format in [Format::Json, Format::Csv, Format::Npz] {
            let bytes = write(format, &set).unwrap();
            let mut back = read(format, &bytes, &options(task)).unwrap();
            if !format.carries_task() {
                back.name.clone_from(&set.name);
                back.source.clone_from(&set.source);
            }
            assert_eq!(back, set, "{task} through {format:?}");
        }
    }
}

#[test]
fn npz_and_csv_without_final_observations_round_trip() {
    let mut set = small_set(Task::Climb);
    for episode in &mut set.episodes {
        episode.states.truncate(5);
        episode.camera = None;
        episode.in_view = None;
    }
    for format in [Format::Csv, Format::Npz] {
        let bytes = write(format, &set).unwrap();
        let mut back = read(format, &bytes, &options(Task::Climb)).unwrap();
        back.name.clone_from(&set.name);
        back.source.clone_from(&set.source);
        assert_eq!(back, set, "{format:?}");
    }
}

#[test]
fn unknown_task_is_rejected() {
    let text = r#"{"task": "hover", "episodes": [{"states": [[1, 2]], "actions": [0]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "unknown task \"hover\": expected one of fixed-altitude, climb, descend, combined"
    );
}

#[test]
fn task_given_that_differs_from_the_files_is_rejected() {
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [0]}]}"#;
    let result = read(Format::Json, text.as_bytes(), &options(Task::Descend));
    assert_eq!(
        message(result),
        "the file is a climb demonstration, but descend was given as its task"
    );
}

#[test]
fn csv_and_npz_need_a_task() {
    assert_eq!(
        message(read(Format::Csv, b"episode,step", &ReadOptions::default())),
        "this format does not record the task: give it (e.g. --task climb or ?task=climb)"
    );
}

#[test]
fn wrong_row_width_names_episode_and_step() {
    let text = r#"{"task": "climb", "episodes": [
        {"states": [[90, 91], [90, 92]], "actions": [0, 1]},
        {"states": [[90, 91], [90, 92, 7]], "actions": [2, 2]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 1, step 1: the state has 3 values, but climb states have 2 (ra_i, ra_a)"
    );
    let csv = "episode,step,ra_i,ra_a,action\n0,0,90,91,0\n0,1,90,2\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::Climb))),
        "CSV line 3: the row has 4 fields, the header 5"
    );
}

#[test]
fn non_finite_values_name_episode_step_and_variable() {
    let csv = "episode,step,ra_i,ra_a,action\n0,0,90,91,0\n0,1,90,NaN,1\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::Climb))),
        "episode 0, step 1: ra_a is NaN, but states must be finite numbers"
    );
    let csv = "episode,step,ra_i,ra_a,action\n0,0,90,91,0\n1,0,-inf,91,1\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::Climb))),
        "episode 1, step 0: ra_i is -inf, but states must be finite numbers"
    );
    // JSON has no NaN; an overflowing number is refused where it stands.
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 1e999]], "actions": [0]}]}"#;
    let error = message(read_json(text));
    assert!(error.starts_with("invalid JSON at episode 0, step 0 (states, value 1): "), "{error}");
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, null]], "actions": [0]}]}"#;
    let error = message(read_json(text));
    assert!(error.starts_with("invalid JSON at episode 0, step 0 (states, value 1): "), "{error}");
    // NPZ carries raw floats, NaN included.
    let mut set = small_set(Task::Climb);
    set.episodes[2].states[3][0] = f64::INFINITY;
    let bytes = npz_bytes_unvalidated(&set);
    assert_eq!(
        message(read(Format::Npz, &bytes, &options(Task::Climb))),
        "episode 2, step 3: ra_i is inf, but states must be finite numbers"
    );
    let mut set = small_set(Task::Combined);
    set.episodes[0].camera.as_mut().unwrap()[4][2] = f64::NAN;
    let bytes = npz_bytes_unvalidated(&set);
    assert_eq!(
        message(read(Format::Npz, &bytes, &options(Task::Combined))),
        "episode 0, step 4: ugv_x is NaN, but states must be finite numbers"
    );
}

#[test]
fn actions_outside_the_table_are_rejected() {
    let text =
        r#"{"task": "climb", "episodes": [{"states": [[90, 91], [90, 91]], "actions": [2, 3]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 0, step 1: action 3 is outside climb's action table (0 to 2)"
    );
    let text =
        r#"{"task": "combined", "episodes": [{"states": [[1,2,3,4,5,6]], "actions": [-1]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 0, step 0: action -1 is outside combined's action table (0 to 23)"
    );
    let csv = "episode,step,cx,cy,ugv_x,ugv_y,action\n4,0,1,2,3,4,8\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::FixedAltitude))),
        "episode 0, step 0: action 8 is outside fixed-altitude's action table (0 to 7)"
    );
    let mut set = small_set(Task::FixedAltitude);
    set.episodes[1].actions[2] = 99;
    let bytes = npz_bytes_unvalidated(&set);
    assert_eq!(
        message(read(Format::Npz, &bytes, &options(Task::FixedAltitude))),
        "episode 1, step 2: action 99 is outside fixed-altitude's action table (0 to 7)"
    );
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [1.5]}]}"#;
    let error = message(read_json(text));
    assert!(error.starts_with("invalid JSON at episode 0, step 0 (actions): "), "{error}");
}

#[test]
fn empty_episodes_and_empty_sets_are_rejected() {
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [0]}, {"states": [], "actions": []}]}"#;
    assert_eq!(message(read_json(text)), "episode 1 is empty: it has no steps");
    let text = r#"{"task": "climb", "episodes": []}"#;
    assert_eq!(message(read_json(text)), "the demonstration set has no episodes");
    let csv = "episode,step,ra_i,ra_a,action\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::Climb))),
        "the demonstration set has no episodes"
    );
    let csv = "episode,step,ra_i,ra_a,action\n0,0,90,91,\n";
    assert_eq!(
        message(read(Format::Csv, csv.as_bytes(), &options(Task::Climb))),
        "episode 0 is empty: it has no steps"
    );
}

#[test]
fn states_and_actions_must_pair_up() {
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [0, 1, 2]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 0: 1 states for 3 actions; an episode has one state per action, or one more (the final observation)"
    );
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91], [90, 91]], "actions": [0],
        "in_view": [true]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 0: in_view has 1 rows, but the episode has 2 states"
    );
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [0],
        "camera": [[1, 2, 3]]}]}"#;
    assert_eq!(
        message(read_json(text)),
        "episode 0, step 0: the camera row has 3 values, but it has 6 (cx, cy, ugv_x, ugv_y, ra_i, ra_a)"
    );
}

#[test]
fn json_structure_errors_say_where() {
    let text = r#"{"task": "climb", "episodes": [{"states": [[90, 91]], "actions": [0], "rewards": [1]}]}"#;
    let error = message(read_json(text));
    assert!(
        error.starts_with("invalid JSON at episode 0 (rewards): unknown field `rewards`"),
        "{error}"
    );
    let error = message(read_json(r#"{"task": "climb", "episodes": [{"states": [[90, "#));
    assert!(error.starts_with("invalid JSON"), "{error}");
    let text = r#"{"format_version": 9, "task": "climb", "episodes": []}"#;
    assert_eq!(
        message(read_json(text)),
        "unsupported format_version 9: this build reads version 1"
    );
    let error = message(read_json(r#"{"task": "climb", "episodes": []} trailing"#));
    assert!(error.starts_with("invalid JSON: trailing characters"), "{error}");
}

#[test]
fn csv_structure_errors_say_where() {
    let read_csv = |text: &str| message(read(Format::Csv, text.as_bytes(), &options(Task::Climb)));
    assert_eq!(
        read_csv("episode,step,ra_a,ra_i,action\n"),
        "CSV line 1: the header must start with episode,step,ra_i,ra_a,action for climb; found episode,step,ra_a,ra_i,action"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action,reward\n"),
        "CSV line 1: unknown column \"reward\": after action only in_view and camera_* columns may follow"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action\n0,0,90,91,0\n0,2,90,91,0\n"),
        "CSV line 3: episode 0: step 2 where step 1 was expected"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action\n0,0,90,91,0\n1,0,90,91,0\n0,1,90,91,0\n"),
        "CSV line 4: episode 0 appears again after other episodes; keep each episode's rows together"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action\n0,0,90,abc,0\n"),
        "CSV line 2: episode 0, step 0: ra_a is \"abc\", not a number"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action\n0,0,90,91,\n0,1,90,91,0\n"),
        "CSV line 3: episode 0, step 1: a row follows the episode's final observation (the row with no action)"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action,in_view\n0,0,90,91,0,maybe\n"),
        "CSV line 2: episode 0, step 0: in_view is \"maybe\", expected true or false"
    );
    assert_eq!(
        read_csv("episode,step,ra_i,ra_a,action\nx,0,90,91,0\n"),
        "CSV line 2: episode is \"x\", not a whole number"
    );
}

#[test]
fn npz_structure_errors_say_what_is_missing() {
    let read_npz = |bytes: &[u8], task| message(read(Format::Npz, bytes, &options(task)));
    assert!(read_npz(b"not a zip", Task::Climb).starts_with("NPZ: not a valid zip archive"));
    let set = small_set(Task::Climb);
    let bytes = write(Format::Npz, &set).unwrap();
    assert_eq!(
        read_npz(&bytes, Task::Combined),
        "NPZ: obs has shape [18, 2], but combined states need shape (rows, 6)"
    );
    let without = rebuild_npz(&bytes, &["indices", "terminal"], &[]);
    assert_eq!(
        read_npz(&without, Task::Climb),
        "NPZ: no episode boundaries: expected an indices array (episode start offsets) or a terminal array"
    );
    let without = rebuild_npz(&bytes, &["acts"], &[]);
    assert_eq!(read_npz(&without, Task::Climb), "NPZ: missing the acts array");
    let bad_indices =
        rebuild_npz(&bytes, &["indices"], &[("indices", npy::write_i64(&[2], &[10, 5]))]);
    assert_eq!(
        read_npz(&bad_indices, Task::Climb),
        "NPZ: indices[1] is 5: episode starts must increase and stay below the 15 steps of acts"
    );
    let short_obs = rebuild_npz(&bytes, &["obs"], &[("obs", npy::write_f64(&[4, 2], &[90.0; 8]))]);
    assert_eq!(
        read_npz(&short_obs, Task::Climb),
        "NPZ: obs has 4 rows for 15 steps in 3 episodes; expected 15 (one per step) or 18 (with each episode's final observation)"
    );
}

#[test]
fn npz_boundaries_from_start_offsets_or_per_step_terminal_flags() {
    let set = small_set(Task::Descend);
    let mut plain = set.clone();
    for episode in &mut plain.episodes {
        episode.states.truncate(5);
        episode.camera = None;
        episode.in_view = None;
    }
    let bytes = write(Format::Npz, &plain).unwrap();
    // Start offsets with the leading 0.
    let with_zero =
        rebuild_npz(&bytes, &["indices"], &[("indices", npy::write_i64(&[3], &[0, 5, 10]))]);
    let back = read(Format::Npz, &with_zero, &options(Task::Descend)).unwrap();
    assert_eq!(back.episodes, plain.episodes);
    // Per-step terminal flags instead of indices.
    let mut flags = vec![false; 15];
    flags[4] = true;
    flags[9] = true;
    flags[14] = true;
    let terminal = rebuild_npz(
        &bytes,
        &["indices", "terminal"],
        &[("terminal", npy::write_bool(&[15], &flags))],
    );
    let back = read(Format::Npz, &terminal, &options(Task::Descend)).unwrap();
    assert_eq!(back.episodes, plain.episodes);
}

#[test]
fn format_comes_from_the_extension() {
    assert_eq!(Format::from_path(std::path::Path::new("a/b.NPZ")).unwrap(), Format::Npz);
    assert_eq!(
        Format::from_path(std::path::Path::new("demo.parquet")).unwrap_err().to_string(),
        "unsupported format \"parquet\": expected .json, .csv or .npz"
    );
}

#[test]
fn statistics_use_camera_rows_when_present_and_the_layout_otherwise() {
    let set = small_set(Task::Climb);
    let statistics = set.statistics();
    assert_eq!((statistics.episodes, statistics.steps), (3, 15));
    assert!(statistics.distance_error.is_some());
    assert_eq!(statistics.in_view_rate, Some(1.0));
    let mut bare = set.clone();
    for episode in &mut bare.episodes {
        episode.camera = None;
        episode.in_view = None;
    }
    let statistics = bare.statistics();
    assert!(statistics.distance_error.is_none(), "climb's layout has no cx, cy");
    assert_eq!(statistics.radius_error, set.statistics().radius_error);
    assert_eq!(statistics.in_view_rate, None);
}

#[test]
fn statistics_leave_the_steps_flagged_out_of_view_out_of_the_errors() {
    let set = small_set(Task::Climb);
    let mut lost = set.clone();
    // The first step of every episode lost, its radius far off: counted as lost, not as error.
    for episode in &mut lost.episodes {
        episode.in_view.as_mut().unwrap()[0] = false;
        episode.camera.as_mut().unwrap()[0][5] = 1e9;
    }
    let statistics = lost.statistics();
    assert_eq!(statistics.in_view_rate, Some(12.0 / 15.0));
    let radius = statistics.radius_error.unwrap();
    assert!(radius.mean < 1e6, "{radius:?}");
    assert_ne!(Some(radius), set.statistics().radius_error);
}

/// NPZ bytes written without validation, to feed bad values to the reader.
fn npz_bytes_unvalidated(set: &DemonstrationSet) -> Vec<u8> {
    npz::write(set).unwrap()
}

/// Copy an archive without some arrays and with others added.
fn rebuild_npz(bytes: &[u8], drop: &[&str], add: &[(&str, Vec<u8>)]) -> Vec<u8> {
    use std::io::{Read, Write};
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(bytes.to_vec())).unwrap();
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default();
    for index in 0..archive.len() {
        let mut file = archive.by_index(index).unwrap();
        let name = file.name().unwrap().to_string();
        if drop.iter().any(|d| format!("{d}.npy") == name) {
            continue;
        }
        let mut content = Vec::new();
        file.read_to_end(&mut content).unwrap();
        writer.start_file(name, options).unwrap();
        writer.write_all(&content).unwrap();
    }
    for (name, content) in add {
        writer.start_file(format!("{name}.npy"), options).unwrap();
        writer.write_all(content).unwrap();
    }
    writer.finish().unwrap().into_inner()
}

/// A set that takes more memory once read than allowed is refused by every reader, naming where
/// it stopped; one within the limit reads as before.
#[test]
fn a_set_beyond_the_memory_limit_is_refused_by_every_reader() {
    for task in [Task::Climb, Task::Combined] {
        let set = small_set(task);
        let needed = set.parsed_bytes();
        for format in [Format::Json, Format::Csv, Format::Npz] {
            let bytes = write(format, &set).unwrap();
            // The NPZ reader holds its decoded arrays beside the rows it makes of them.
            let room = if format == Format::Npz { 3 * needed } else { needed };
            let within = ReadOptions { max_parsed_bytes: Some(room), ..options(task) };
            read(format, &bytes, &within).unwrap_or_else(|e| panic!("{format:?}: {e}"));
            let below = ReadOptions { max_parsed_bytes: Some(needed / 2), ..options(task) };
            let refused = read(format, &bytes, &below).unwrap_err();
            assert!(matches!(refused, Error::TooLarge { .. }), "{format:?}: {refused}");
            assert!(refused.to_string().contains(&format!("more than {}", needed / 2)));
        }
    }
    let refused = read(
        Format::Json,
        &write(Format::Json, &small_set(Task::Climb)).unwrap(),
        &ReadOptions { max_parsed_bytes: Some(400), ..ReadOptions::default() },
    )
    .unwrap_err()
    .to_string();
    assert!(refused.starts_with("episode 0 ("), "the JSON reader says where: {refused}");
}

/// An NPZ of millions of 1-byte zeros (a few kilobytes compressed, within the decompressed cap)
/// is refused from its arrays' headers, before its values are widened to 8 bytes each.
#[test]
fn a_small_npz_of_many_one_byte_steps_is_refused_before_it_is_decoded() {
    use std::io::Write;
    let steps = 5_000_000usize;
    let array = |descr: &str, shape: &[usize], size: usize| {
        npy::write(descr, shape, &vec![0u8; shape.iter().product::<usize>() * size])
    };
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let deflate = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in [
        ("obs", array("|i1", &[steps, 2], 1)),
        ("acts", array("|i1", &[steps], 1)),
        ("indices", array("<i8", &[1], 8)),
    ] {
        writer.start_file(format!("{name}.npy"), deflate).unwrap();
        writer.write_all(&bytes).unwrap();
    }
    let bomb = writer.finish().unwrap().into_inner();
    assert!(bomb.len() < 100_000, "{} bytes compressed", bomb.len());
    let limited = ReadOptions { max_parsed_bytes: Some(128 << 20), ..options(Task::Climb) };
    let refused = read(Format::Npz, &bomb, &limited).unwrap_err().to_string();
    assert!(refused.starts_with("NPZ obs.npy: the set takes more than"), "{refused}");
}

fn any_task() -> impl Strategy<Value = Task> {
    prop_oneof![
        Just(Task::FixedAltitude),
        Just(Task::Climb),
        Just(Task::Descend),
        Just(Task::Combined)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512), task in any_task()) {
        for format in [Format::Json, Format::Csv, Format::Npz] {
            let _ = read(format, &bytes, &options(task));
        }
        let _ = npy::read(&bytes);
    }

    #[test]
    fn truncated_and_corrupted_files_never_panic(
        task in any_task(),
        cut in 0.0f64..1.0,
        flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 0..4),
    ) {
        let set = small_set(task);
        for format in [Format::Json, Format::Csv, Format::Npz] {
            let mut bytes = write(format, &set).unwrap();
            for (position, value) in &flips {
                let index = ((bytes.len() as f64) * position) as usize;
                if let Some(byte) = bytes.get_mut(index) {
                    *byte = *value;
                }
            }
            let length = ((bytes.len() as f64) * cut) as usize;
            let _ = read(format, &bytes[..length], &options(task));
            let _ = read(format, &bytes, &options(task));
        }
    }

    #[test]
    fn csv_lines_of_random_fields_never_panic(
        rows in proptest::collection::vec(proptest::collection::vec("[-0-9a-zA-Z.,\" ]{0,8}", 0..8), 0..8)
    ) {
        let mut text = String::from("episode,step,ra_i,ra_a,action,in_view\n");
        for row in rows {
            text.push_str(&row.join(","));
            text.push('\n');
        }
        let _ = read(Format::Csv, text.as_bytes(), &options(Task::Climb));
    }
}

/// A seeded subset: distinct indices in order, as many as asked, the smaller budget's within
/// the larger's, the same for the same seed, and none when more are asked than there are.
#[test]
fn chosen_episodes_are_distinct_sorted_nested_and_seeded() {
    let four = chosen_episodes(23, 4, 7).unwrap();
    let ten = chosen_episodes(23, 10, 7).unwrap();
    assert_eq!(four.len(), 4);
    assert_eq!(ten.len(), 10);
    assert!(ten.windows(2).all(|w| w[0] < w[1]) && ten.iter().all(|i| *i < 23));
    assert!(four.iter().all(|i| ten.contains(i)), "{four:?} within {ten:?}");
    assert_eq!(chosen_episodes(23, 10, 7).unwrap(), ten);
    assert_ne!(chosen_episodes(23, 10, 8).unwrap(), ten);
    assert_eq!(chosen_episodes(5, 5, 1).unwrap(), vec![0, 1, 2, 3, 4]);
    assert_eq!(chosen_episodes(5, 6, 1), None);
    assert_eq!(chosen_episodes(0, 0, 1), Some(Vec::new()));
}
