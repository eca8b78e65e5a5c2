//! The bench binaries' command lines: `--help` names every flag, a bad value is a usage error.
//!
//! Nothing here runs a benchmark: every command either prints its help or is refused while its
//! arguments are parsed. Each run is bounded, so a binary that wrongly accepted its arguments
//! (and started measuring) fails the test in seconds instead of loading the machine.

#[path = "../../tests/support/help_text.rs"]
mod help_text;
use help_text::flag_help as section;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const BOUND: Duration = Duration::from_secs(20);

/// A binary at its compile-time path, or in `$UAV_RT_BIN_DIR` (the copy the CI's second,
/// unprivileged pass runs from).
fn resolve(bin: &str) -> std::path::PathBuf {
    let path = std::path::Path::new(bin);
    match std::env::var_os("UAV_RT_BIN_DIR") {
        Some(dir) => std::path::Path::new(&dir).join(path.file_name().expect("a file name")),
        None => path.to_path_buf(),
    }
}

/// Runs `bin args`, killing it after [`BOUND`].
fn run(bin: &str, args: &[&str]) -> Output {
    let mut child = Command::new(resolve(bin))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{bin}: {e}"));
    let end = Instant::now() + BOUND;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{bin} {args:?} still running after {BOUND:?}: it did not refuse its arguments");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// `--help` exits 0 and names every flag (and, with `--help` rather than `-h`, the long
/// description).
fn help_names(bin: &str, flags: &[&str], about: &str) {
    let out = run(bin, &["--help"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{bin} --help: {text}");
    for flag in flags {
        assert!(text.contains(flag), "{bin} --help lacks {flag}:\n{text}");
    }
    assert!(
        text.contains(about),
        "{bin} --help lacks `{about}`:\n{text}"
    );
}

/// `--help` states each flag's default: `(flag, default)`.
fn help_states_defaults(bin: &str, defaults: &[(&str, &str)]) {
    let out = run(bin, &["--help"]);
    let text = String::from_utf8_lossy(&out.stdout);
    for (flag, default) in defaults {
        let s = section(&text, flag);
        assert!(
            s.contains(&format!("[default: {default}]")),
            "{bin} --help: {flag} does not state its default {default}:\n{s}"
        );
    }
}

/// `args` is refused with status 2 and the rule, in words.
fn refused_with(bin: &str, args: &[&str], rule: &str) {
    let out = run(bin, args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{bin} {args:?}: {err}");
    assert!(
        err.contains(rule),
        "{bin} {args:?} does not say `{rule}`: {err}"
    );
}

/// `args` is refused with status 2 (a usage error) and a line naming `flag`.
fn refused(bin: &str, args: &[&str], flag: &str) {
    let out = run(bin, args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{bin} {args:?}: {err}");
    assert!(
        err.contains("error:") && err.contains(flag),
        "{bin} {args:?} does not name {flag}: {err}"
    );
}

const STACK: &str = env!("CARGO_BIN_EXE_stack");
const CHAOS: &str = env!("CARGO_BIN_EXE_chaos");
const TRANSPORT: &str = env!("CARGO_BIN_EXE_transport");
const SPEED: &str = env!("CARGO_BIN_EXE_speed");

#[test]
fn speed_help_names_every_flag_and_states_its_defaults() {
    help_names(
        SPEED,
        &[
            "--reps <N>",
            "--sim-s <S>",
            "--lockstep-s <S>",
            "--scenario <FILE>",
            "--out <DIR>",
        ],
        "Faster than real time, side by side",
    );
    help_states_defaults(
        SPEED,
        &[
            ("--reps", "5"),
            ("--sim-s", "60"),
            ("--lockstep-s", "20"),
            ("--scenario", "scenarios/square-wind.toml"),
            ("--out", "results"),
        ],
    );
    let out = run(SPEED, &["--help"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(section(&text, "--out").contains("DIR/speed"), "{text}");
}

#[test]
fn speed_refuses_bad_values_with_their_rule() {
    refused_with(SPEED, &["--reps", "0"], "must be at least 1");
    refused_with(
        SPEED,
        &["--lockstep-s", "x"],
        "a whole number of at least 1",
    );
    refused_with(SPEED, &["--sim-s", "0"], "must be at least 1");
    refused(
        SPEED,
        &["--scenario", "/nonexistent/scenario.toml"],
        "--scenario",
    );
    refused(SPEED, &["--bogus"], "--bogus");
}

#[test]
fn stack_help_names_every_flag() {
    help_names(
        STACK,
        &[
            "--seconds <S>",
            "--out <DIR>",
            "--fifo <PRIO>",
            "--load-core <N>",
            "--cyclictest",
            "- both:",
            "- default:",
            "- laptop:",
            "- off:",
        ],
        "beside `cyclictest`",
    );
}

#[test]
fn stack_refuses_bad_values_naming_the_flag() {
    refused(STACK, &["--seconds", "0.5"], "--seconds");
    refused(STACK, &["--seconds", "inf"], "--seconds");
    refused(STACK, &["--fifo", "0"], "--fifo");
    refused(STACK, &["--fifo", "100"], "--fifo");
    refused(STACK, &["--load-core", "x"], "--load-core");
    refused(STACK, &["--cyclictest", "sometimes"], "--cyclictest");
    refused(STACK, &["--bogus"], "--bogus");
}

#[test]
fn chaos_help_names_every_flag() {
    help_names(
        CHAOS,
        &[
            "--kills <N>",
            "--seed <S>",
            "--per-run <K>",
            "--gap-s <G>",
            "--duration <S>",
            "--config <FILE>",
            "--fifo <PRIO>",
            "--out <DIR>",
        ],
        "random SIGKILLs",
    );
}

#[test]
fn chaos_refuses_bad_values_naming_the_flag() {
    refused(CHAOS, &["--kills", "0"], "--kills");
    refused(CHAOS, &["--per-run", "0"], "--per-run");
    refused(CHAOS, &["--gap-s", "0.5"], "--gap-s");
    refused(CHAOS, &["--gap-s", "NaN"], "--gap-s");
    refused(CHAOS, &["--fifo", "100"], "--fifo");
    refused(CHAOS, &["--seed=-1"], "--seed");
    refused(CHAOS, &["--duration", "4"], "--duration");
    refused(
        CHAOS,
        &["--duration", "10", "--per-run", "20"],
        "--duration",
    );
    refused(
        CHAOS,
        &["--config", "/nonexistent/scenario.toml"],
        "--config",
    );
}

#[test]
fn transport_help_names_every_flag() {
    help_names(
        TRANSPORT,
        &[
            "--samples <N>",
            "--warmup <N>",
            "--interval-us <U>",
            "--dma",
            "- both:",
            "- off:",
            "- on:",
            "--fifo <PRIO>",
            "--out <DIR>",
        ],
        "One-way latency",
    );
}

#[test]
fn transport_refuses_bad_values_naming_the_flag() {
    refused(TRANSPORT, &["--samples", "0"], "--samples");
    refused(TRANSPORT, &["--interval-us", "0"], "--interval-us");
    refused(TRANSPORT, &["--dma", "maybe"], "--dma");
    refused(TRANSPORT, &["--warmup", "many"], "--warmup");
    refused(TRANSPORT, &["--fifo"], "--fifo");
}

#[test]
fn every_bench_help_states_the_defaults() {
    help_states_defaults(
        STACK,
        &[
            ("--seconds", "10"),
            ("--out", "results"),
            ("--fifo", "50"),
            ("--load-core", "0"),
            ("--cyclictest", "both"),
            ("--priority-order", "both"),
            ("--pairs", "3"),
            ("--only", "all"),
        ],
    );
    help_states_defaults(
        CHAOS,
        &[
            ("--kills", "200"),
            ("--seed", "1"),
            ("--per-run", "20"),
            ("--gap-s", "1.5"),
            ("--fifo", "0"),
            ("--freezes", "0"),
            ("--out", "results"),
        ],
    );
    help_states_defaults(
        TRANSPORT,
        &[
            ("--samples", "20000"),
            ("--warmup", "1000"),
            ("--interval-us", "500"),
            ("--dma", "both"),
            ("--out", "results"),
        ],
    );
}

#[test]
fn the_benches_name_their_output_folder_alike_and_say_where_the_report_goes() {
    for (bin, dir) in [(STACK, "stack"), (CHAOS, "chaos"), (TRANSPORT, "transport")] {
        let out = run(bin, &["--help"]);
        let text = String::from_utf8_lossy(&out.stdout);
        let s = section(&text, "--out");
        assert!(s.contains(&format!("DIR/{dir}")), "{bin}: {s}");
    }
}

#[test]
fn a_refused_value_is_refused_with_its_rule() {
    refused_with(TRANSPORT, &["--samples", "0"], "must be at least 1");
    refused_with(
        TRANSPORT,
        &["--samples", "x"],
        "a whole number of at least 1",
    );
    refused_with(TRANSPORT, &["--fifo", "100"], "from 1 to 99");
    refused_with(TRANSPORT, &["--interval-us", "2000000"], "at most 1000000");
    refused_with(CHAOS, &["--kills", "0"], "must be at least 1");
    refused_with(CHAOS, &["--fifo", "100"], "from 1 to 99, or 0");
    refused_with(CHAOS, &["--gap-s", "0.5"], "at least 0.51");
    refused_with(STACK, &["--fifo", "0"], "from 1 to 99");
    refused_with(STACK, &["--seconds", "0.5"], "at least 1");
}
