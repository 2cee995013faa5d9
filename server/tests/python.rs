//! The Python package `abs_uav` (`python/`): its pytest suite against a wheel built from this
//! checkout, under Gymnasium 1.x with Stable-Baselines3 and under Gymnasium 0.29 (imitation
//! 1.0.1's pin, with imitation itself), with this build's `abs` binary for the files the Rust
//! side writes.
//!
//! The interpreters are the virtual environments `.ci/run` makes (`~/.cache/abs-libtorch`,
//! which holds torch for Stable-Baselines3, and `~/.cache/abs-imitation`), or
//! `ABS_PYTHON_GYMNASIUM1` / `ABS_PYTHON_GYMNASIUM0`. Where one is missing the run is skipped
//! with a message, except under `CI=true`.
//!
//! Under Gymnasium 1.x the package's types are checked too: `mypy --strict` over the package
//! (its settings in `python/pyproject.toml`), and `stubtest`, which imports the installed
//! native module and checks every name and signature of `abs_uav/_native.pyi` against it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// An interpreter that imports `gymnasium` of this major version, `pytest` and the modules
/// `also` names.
fn interpreter(variable: &str, venv: &str, major: u32, also: &str) -> Option<PathBuf> {
    let path = match std::env::var(variable) {
        Ok(path) => PathBuf::from(path),
        Err(_) => {
            Path::new(&std::env::var("HOME").ok()?).join(".cache").join(venv).join("bin/python")
        }
    };
    let check = format!(
        "import gymnasium, pytest{also}; assert int(gymnasium.__version__.split('.')[0]) == {major}"
    );
    let ready = Command::new(&path)
        .args(["-c", &check])
        .output()
        .is_ok_and(|output| output.status.success());
    ready.then_some(path)
}

fn run(command: &mut Command, what: &str) {
    let output = command.output().unwrap_or_else(|error| panic!("{what}: {error}"));
    assert!(
        output.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    eprintln!("{what}:\n{}", String::from_utf8_lossy(&output.stdout));
}

/// Build the wheel with `python`'s maturin, into a target directory of its own (this `cargo
/// test` holds the workspace's lock while tests run).
fn build_wheel(python: &Path, root: &Path) -> PathBuf {
    let wheels = root.join("target/python/wheels");
    let _ = std::fs::remove_dir_all(&wheels);
    run(
        Command::new(python)
            .args(["-m", "maturin", "build", "--profile", "dev", "--manifest-path"])
            .arg(root.join("python/Cargo.toml"))
            .arg("--out")
            .arg(&wheels)
            .env("CARGO_TARGET_DIR", root.join("target/python")),
        "maturin build",
    );
    std::fs::read_dir(&wheels)
        .expect("the wheel directory")
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| path.extension().is_some_and(|e| e == "whl"))
        .expect("maturin wrote a wheel")
}

#[test]
fn the_python_package_passes_its_tests_under_gymnasium_1_and_0_29() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace").to_owned();
    let interpreters = [
        (
            "Gymnasium 1.x",
            interpreter(
                "ABS_PYTHON_GYMNASIUM1",
                "abs-libtorch",
                1,
                ", maturin, stable_baselines3, pandas, mypy",
            ),
        ),
        (
            "Gymnasium 0.29",
            interpreter("ABS_PYTHON_GYMNASIUM0", "abs-imitation", 0, ", pandas, imitation"),
        ),
    ];
    if interpreters.iter().any(|(_, python)| python.is_none()) {
        assert!(
            std::env::var("CI").is_err(),
            "CI must install both Python environments (see .ci/run)"
        );
        eprintln!(
            "skipped: no Python environments with gymnasium and pytest (and maturin, stable-baselines3, pandas, minari, mypy; imitation) (see .ci/run, or set ABS_PYTHON_GYMNASIUM1 and ABS_PYTHON_GYMNASIUM0)"
        );
        return;
    }
    let builder = interpreters[0].1.as_deref().expect("checked above");
    let wheel = build_wheel(builder, &root);
    for (name, python) in &interpreters {
        let python = python.as_deref().expect("checked above");
        run(
            Command::new(python)
                .args(["-m", "pip", "install", "--quiet", "--force-reinstall", "--no-deps"])
                .arg(&wheel),
            &format!("pip install the wheel ({name})"),
        );
        run(
            Command::new(python)
                .args(["-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider"])
                .arg(root.join("python/tests"))
                .current_dir(root.join("python/tests"))
                .env("ABS_BIN", env!("CARGO_BIN_EXE_abs"))
                .env("PYTHONDONTWRITEBYTECODE", "1"),
            &format!("pytest ({name})"),
        );
    }
    check_types(builder, &root);
}

/// `mypy --strict` over the package's source, and `stubtest` of the installed native module
/// against its stub (from a directory without the source, so the installed package is the one
/// imported).
fn check_types(python: &Path, root: &Path) {
    let cache = root.join("target/python/mypy-cache");
    run(
        Command::new(python)
            .args(["-m", "mypy", "--config-file", "pyproject.toml", "--cache-dir"])
            .arg(&cache)
            .current_dir(root.join("python")),
        "mypy --strict",
    );
    run(
        Command::new(python)
            .args(["-m", "mypy.stubtest", "abs_uav._native"])
            .current_dir(root.join("target/python")),
        "stubtest abs_uav._native",
    );
}
