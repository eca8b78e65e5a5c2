//! The Python `mcap` package (PyPI), the independent reader of the MCAP flight log, through
//! `tests/mcap_read.py`. The interpreter is `$UAV_RT_PYTHON` (CI's virtual environment), else
//! `python3`. Without the package a test skips with a note, unless
//! `$UAV_RT_REQUIRE_PYTHON_MCAP` is set (CI sets it): then it fails.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use super::scratch;

const READER: &str = include_str!("../mcap_read.py");

/// The Python interpreter with the `mcap` package, or `None` (after a note) where it is not
/// installed and not required.
pub fn python(test: &str) -> Option<PathBuf> {
    let python = std::env::var_os("UAV_RT_PYTHON")
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from("python3"), PathBuf::from);
    let probe = Command::new(&python)
        .args(["-c", "import mcap.reader, mcap.stream_reader"])
        .output();
    if probe.as_ref().is_ok_and(|o| o.status.success()) {
        return Some(python);
    }
    let why = match probe {
        // the last line of the traceback: `ModuleNotFoundError: No module named 'mcap'`
        Ok(o) => String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("")
            .to_string(),
        Err(e) => e.to_string(),
    };
    let required = std::env::var_os("UAV_RT_REQUIRE_PYTHON_MCAP").is_some_and(|v| !v.is_empty());
    assert!(
        !required,
        "{test}: UAV_RT_REQUIRE_PYTHON_MCAP is set but {} cannot import the Python `mcap` \
         package ({why}); .ci/run installs it into /opt/uav-rt-ci/venv and sets UAV_RT_PYTHON",
        python.display()
    );
    eprintln!(
        "SKIPPED {test}: {} has no Python `mcap` package ({why}); `pip install mcap` (or set \
         UAV_RT_PYTHON to an interpreter that has it) to run it",
        python.display()
    );
    None
}

/// What `mcap_read.py` found in `file`, read `mode` (`indexed` or `stream`).
pub fn read_mcap(python: &Path, file: &Path, mode: &str) -> Value {
    // A file of its own per call: tests run side by side, and a script rewritten while
    // another Python reads it runs as an empty file (exit 0, no output).
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let script = scratch("mcap", &format!("mcap_read-{}-{n}.py", std::process::id()));
    std::fs::write(&script, READER).unwrap();
    let out = Command::new(python)
        .arg(&script)
        .arg(file)
        .arg(mode)
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&script);
    assert!(
        out.status.success(),
        "mcap_read.py {} {mode}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("mcap_read.py printed no JSON ({e})"))
}
