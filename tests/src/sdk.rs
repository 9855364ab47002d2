//! The SDK examples the tests run: the Rust PD controller (`examples/rust-pd`), the C one
//! compiled with the system `cc` against the SDK's C library, and the Python one on the
//! Python SDK. Built once per test process, for this test's profile.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps")
        .to_path_buf()
}

fn cargo_build(package: &str) {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let mut build = Command::new(cargo);
    build.args(["build", "--quiet", "-p", package]);
    if profile_dir().file_name().and_then(|n| n.to_str()) == Some("release") {
        build.arg("--release");
    }
    let status = build.status().expect("run cargo build");
    assert!(status.success(), "cargo build -p {package} failed");
}

/// The Rust example's executable.
pub fn rust_pd() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            cargo_build("pd-controller");
            profile_dir().join("pd-controller")
        })
        .clone()
}

/// The C example, compiled with `cc` against `libgantry_hil` (the hil-sdk-c package) (built for this profile).
pub fn c_pd() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            cargo_build("hil-sdk-c");
            let lib_dir = profile_dir();
            let out = lib_dir.join("pd_controller_c");
            let status = Command::new("cc")
                .args(["-O2", "-ffp-contract=off", "-Wall", "-Werror", "-I"])
                .arg(repo().join("sdk/include"))
                .arg(repo().join("examples/c/pd_controller.c"))
                .arg("-L")
                .arg(&lib_dir)
                .args(["-lgantry_hil", "-lm"])
                .arg(format!("-Wl,-rpath,{}", lib_dir.display()))
                .arg("-o")
                .arg(&out)
                .status()
                .expect("run cc (the system C compiler)");
            assert!(
                status.success(),
                "cc failed to build examples/c/pd_controller.c"
            );
            out
        })
        .clone()
}

/// The command that runs the Python example: the test environment's python with the SDK
/// on its path.
pub fn python_pd() -> (PathBuf, PathBuf, PathBuf) {
    (
        crate::python::python(),
        repo().join("examples/python/pd_controller.py"),
        repo().join("sdk/python"),
    )
}

/// The scenario of `examples/pd-<lang>.toml`, with its command pointing at what this test
/// built (the example's own paths are relative to the repository root).
pub fn example_scenario(lang: &str) -> String {
    let path = repo().join(format!("examples/pd-{lang}.toml"));
    let text = std::fs::read_to_string(&path).expect("read the example scenario");
    let command = match lang {
        "rust" => format!("command = [{:?}]", rust_pd().display().to_string()),
        "c" => format!("command = [{:?}]", c_pd().display().to_string()),
        "python" => {
            let (python, script, sdk) = python_pd();
            format!(
                "command = [{:?}, {:?}]\nenv = {{ PYTHONPATH = {:?} }}",
                python.display().to_string(),
                script.display().to_string(),
                sdk.display().to_string()
            )
        }
        other => panic!("no example in {other}"),
    };
    text.lines()
        .map(|line| {
            if line.starts_with("command = ") {
                command.clone()
            } else {
                line.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}
