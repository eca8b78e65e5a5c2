//! The latency histograms of a real run: counts against cycles, the
//! `.hgrm` files against the V2 logs, exact merging, the report and plots,
//! and deadline misses from a loop made to overrun. No test asserts a
//! latency or a wall time: the figures belong in bench/.

mod common;

use std::time::Duration;

use common::*;
use uav_report::latency::{from_interval_log, merge, parse_hgrm, read_run_histograms};

fn fly(run: &Run, config: &str, seconds: &str) -> Summary {
    let cfg = run.config("latency.toml", config);
    let mut cmd = run.run_cmd(&["--duration", seconds, "--config"]);
    cmd.arg(&cfg);
    assert_success(&run_bounded(&mut cmd, Duration::from_secs(60)), "run");
    run.assert_nothing_left();
    run.summary()
}

/// `<process>.latency.json` of the run, typed.
fn process_report(run: &Run, process: &str) -> run_files::ProcessLatencyReport {
    uav_report::latency::read_process_report(&run.path("out"), process)
        .unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn a_short_run_writes_histograms_report_plots_and_the_latency_block_and_the_counts_match() {
    let _lock = realtime_lock();
    let run = Run::new("lat");
    let s = fly(&run, "", "4");
    // The latency block: every process, the metrics of README "Latency and deadlines" (each
    // with every figure: the type has them all).
    let lat = &s.latency;
    for (process, metrics) in [
        (
            "plant",
            &[
                "wakeup_lateness",
                "execution",
                "response",
                "input_age_actuator",
                "end_to_end_imu",
                "end_to_end_camera",
            ][..],
        ),
        (
            "position",
            &[
                "wakeup_lateness",
                "execution",
                "response",
                "input_age_camera",
            ][..],
        ),
        (
            "attitude",
            &[
                "wakeup_lateness",
                "execution",
                "response",
                "input_age_imu",
                "input_age_setpoint",
            ][..],
        ),
    ] {
        for m in metrics {
            assert!(
                lat.0.get(process).is_some_and(|p| p.contains_key(*m)),
                "latency.{process}.{m} missing: {lat:?}"
            );
        }
    }
    let md = std::fs::read_to_string(run.out("latency.md")).unwrap();
    assert!(
        md.contains("| process") && md.contains("p99.9") && md.contains("attitude"),
        "{md}"
    );
    for plot in [
        "flight.png",
        "latency.wakeup_lateness.png",
        "latency.response.png",
        "latency.end_to_end_imu.png",
    ] {
        let meta = std::fs::metadata(run.out(plot)).unwrap_or_else(|_| panic!("no {plot}"));
        assert!(meta.len() > 1000, "{plot} is empty");
    }
    // Histogram counts match the cycles each loop ran.
    for p in &s.processes {
        let name = p.name.as_str();
        let report = process_report(&run, name);
        let lp = &report.loops[0];
        let (cycles, skipped, published) = (lp.cycles, lp.skipped, lp.published);
        assert_eq!(cycles, p.cycles, "{name}: timer and loop disagree");
        let n = |m: &str| {
            lp.metrics
                .get(m)
                .unwrap_or_else(|| panic!("{name}: no metric {m}"))
                .p
                .n
        };
        assert_eq!(
            n("wakeup_lateness"),
            cycles + skipped,
            "{name}: one lateness per release, skipped ones back-filled"
        );
        assert_eq!(n("execution"), published, "{name}");
        assert!(
            n("response") >= published && n("response") <= published + skipped,
            "{name}"
        );
        assert_eq!(
            lat.metric(name, "wakeup_lateness").unwrap().p.n,
            cycles + skipped
        );
    }
}

#[test]
fn hgrm_files_parse_in_four_columns_agree_with_the_v2_logs_and_merging_is_exact() {
    let _lock = realtime_lock();
    let run = Run::new("hgrm");
    let s = fly(&run, "", "3");
    let dir = run.path("out");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap().flatten() {
        let path = entry.path();
        if path.extension().is_none_or(|e| e != "hgrm") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        // The plotter's layout: a header line, then four numeric columns.
        let data: Vec<&str> = text
            .lines()
            .filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit()))
            .collect();
        assert!(
            text.lines().any(|l| l.contains("Value")
                && l.contains("Percentile")
                && l.contains("TotalCount"))
        );
        for l in &data {
            let cols: Vec<&str> = l.split_whitespace().collect();
            assert!(
                cols.len() == 4 || (cols.len() == 3 && l.contains("1.000000")),
                "{}: {l}",
                path.display()
            );
            assert!(cols.iter().take(3).all(|c| c.parse::<f64>().is_ok()), "{l}");
        }
        let hgrm = parse_hgrm(&text).unwrap();
        // the unit, in the footer: every line that is not a row is blank, the header or `#`
        assert_eq!((hgrm.unit.as_str(), hgrm.unit_ratio), ("us", 1000.0));
        assert!(
            text.lines()
                .filter(|l| !data.contains(l) && !l.trim().is_empty())
                .all(|l| l.starts_with('#') || l.contains("1/(1-Percentile)")),
            "{text}"
        );
        let hlog =
            from_interval_log(&std::fs::read_to_string(path.with_extension("hlog")).unwrap())
                .unwrap();
        assert_eq!(hgrm.total_count, hlog.len(), "{}", path.display());
        assert!(
            (hgrm.max - hlog.max() as f64 / 1000.0).abs() <= hgrm.max * 1e-3 + 0.01,
            "{}",
            path.display()
        );
        let last = hgrm.rows.last().unwrap();
        assert_eq!(last.total_count, hlog.len());
        checked += 1;
    }
    assert!(checked >= 15, "only {checked} .hgrm files");
    // Merging the processes' response histograms is exact.
    let all = read_run_histograms(&dir).unwrap();
    let responses: Vec<_> = all
        .iter()
        .filter(|(_, _, m, _)| m == "response")
        .map(|(_, _, _, h)| h)
        .collect();
    assert_eq!(responses.len(), 3);
    let merged = merge(responses.iter().copied());
    assert_eq!(merged.len(), responses.iter().map(|h| h.len()).sum::<u64>());
    assert_eq!(
        merged.max(),
        responses.iter().map(|h| h.max()).max().unwrap()
    );
    let all_response = s.latency.metric("all", "response").unwrap();
    assert_eq!(all_response.p.n, merged.len());
    assert_eq!(all_response.p.max_ns, merged.max());
}

#[test]
fn an_overrunning_loop_counts_its_misses_and_skipped_releases() {
    let _lock = realtime_lock();
    let run = Run::new("over");
    // Every 250th attitude cycle busy-waits 2.5 ms: its response is over the
    // 1 ms deadline, and the release 1 ms after it has wholly passed when the
    // loop gets back (skipped; the one at 2 ms runs late).
    let s = fly(
        &run,
        "[testing]\noverrun_loop = \"attitude\"\noverrun_us = 2500\noverrun_every = 250\n",
        "4",
    );
    let report = process_report(&run, "attitude");
    let lp = &report.loops[0];
    // The overrun comes before a publish: every 250th published cycle. How
    // many cycles published is the host's (about 4000 here); at least 4
    // overruns (1000 cycles) make the counts below mean something.
    let published = lp.published;
    let overruns = published / 250;
    assert!(overruns >= 4, "{published} published cycles");
    let (misses, skipped) = (lp.misses, lp.skipped);
    assert!(
        skipped >= overruns,
        "skipped {skipped} for {overruns} overruns"
    );
    assert!(
        misses >= 2 * overruns,
        "misses {misses} for {overruns} overruns: each is a late response and a skipped release"
    );
    assert!(lp.longest_miss_run >= 2);
    // Every release due either ran or was skipped.
    let r = s.process("attitude").unwrap().releases.unwrap();
    assert_eq!(r.ran + r.skipped, r.due, "{r:?}");
    assert_eq!(r.skipped, skipped, "{r:?}");
    // latency.md: the loop's one miss line is these counts, over its releases (cycles that ran
    // plus releases skipped); the metric rows have no misses column.
    let md = std::fs::read_to_string(run.path("out").join("latency.md")).unwrap();
    let releases = lp.cycles + skipped;
    let line = format!(
        "| attitude | attitude | {:.1} | {misses} / {releases} | {:.3} | {} |",
        lp.deadline_ns as f64 / 1000.0,
        100.0 * misses as f64 / releases as f64,
        lp.longest_miss_run
    );
    assert_eq!(md.lines().filter(|l| *l == line).count(), 1, "{line}\n{md}");
    assert!(
        misses >= overruns + skipped,
        "misses {misses}: at least the {overruns} late responses and the {skipped} skipped releases"
    );
    for l in md.lines().filter(|l| l.starts_with("| all | * |")) {
        // process, loop, metric, n, five percentiles, max
        assert_eq!(l.matches('|').count(), 11, "{l}");
    }
    // Corrected for coordinated omission: the back-filled responses reach past two periods.
    assert!(s.latency.metric("attitude", "response").unwrap().p.max_ns >= 2_500_000);
    // The other loops were not asked to overrun.
    let cfg_free = process_report(&run, "position");
    assert!(cfg_free.loops[0].cycles > 0);
}

/// The keys of `summary.json` as the README's "Run directory", "Latency" and
/// "Faults" sections document them, read as untyped JSON: a key renamed on both
/// sides of `uav_report::run_files` (writer and readers) still fails here.
#[test]
fn with_the_plot_font_missing_a_run_says_so_once_and_draws_its_pngs_in_the_bitmap_font() {
    let run = Run::new("nofont");
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "1"]);
    cmd.env("UAV_RT_PLOT_FONT", "/nonexistent/uav-rt/NoSuchFont.ttf");
    let out = run_bounded(&mut cmd, Duration::from_secs(60));
    assert_success(&out, "run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let said = stderr
        .lines()
        .filter(|l| l.starts_with("UAV_RT_PLOT_FONT: /nonexistent/uav-rt/NoSuchFont.ttf"))
        .count();
    assert_eq!(said, 1, "{stderr}");
    for png in ["flight.png", "latency.response.png"] {
        let bytes = std::fs::read(run.out(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
}

#[test]
fn with_report_plots_off_a_run_draws_no_chart_and_writes_the_rest_of_its_report() {
    let run = Run::new("noplots");
    let cfg = run.config("noplots.toml", "[report]\nplots = false\n");
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "1", "--config"]);
    cmd.arg(&cfg);
    assert_success(&run_bounded(&mut cmd, Duration::from_secs(60)), "run");
    let mut files: Vec<String> = std::fs::read_dir(run.path("out"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert!(
        !files
            .iter()
            .any(|f| f.ends_with(".png") || f.ends_with(".svg")),
        "{files:?}"
    );
    for kept in [
        "summary.json",
        "latency.md",
        "deviation.csv",
        "truth.csv",
        "flight.mcap",
    ] {
        assert!(files.iter().any(|f| f == kept), "{kept}: {files:?}");
    }
    let s = run.summary();
    assert!(s.plots.is_empty(), "{:?}", s.plots);
    assert!(s.latency.0.contains_key("attitude"), "{:?}", s.latency);
    assert!(s.recorder.truth_rows > 0 && s.final_position_error_m.is_finite());
    run.assert_nothing_left();
}

#[test]
fn summary_json_has_every_key_the_readme_documents() {
    let run = Run::new("keys");
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "1"]);
    assert_success(&run_bounded(&mut cmd, Duration::from_secs(60)), "run");
    let s = run.summary_json();
    // The typed module reads every key there is and writes the same file back.
    assert_eq!(serde_json::to_value(run.summary()).unwrap(), s);
    let has = |v: &serde_json::Value, key: &str, what: &str| {
        assert!(
            v.as_object().is_some_and(|o| o.contains_key(key)),
            "{what} has no `{key}`: {v:#}"
        );
    };
    for key in [
        "run_id",
        "mode",
        "duration_s",
        "wall_s",
        "final_position_error_m",
        "max_tilt_deg",
        "thrust_min_n",
        "thrust_max_n",
        "processes",
        "restarts",
        "realtime_refused",
        "kills",
        "faults",
        "recorder",
        "config",
        "diverged",
        "latency",
        "plots",
    ] {
        has(&s, key, "summary.json");
    }
    assert_eq!(s["mode"], "lockstep");
    assert!(s["diverged"].is_null(), "a flight that flew: {s:#}");
    for key in [
        "truth_rows",
        "setpoint_rows",
        "actuator_rows",
        "truth_lost",
        "setpoint_lost",
        "actuator_lost",
        "mcap_messages",
        "imu_lost",
        "camera_lost",
        "events_rows",
        "events_lost",
        "mcap_dropped",
        "thread_cpu_us",
        "mcap_thread_cpu_us",
        "held_bytes",
        "held_bound_reached",
    ] {
        has(&s["recorder"], key, "recorder");
    }
    let processes = s["processes"].as_array().expect("processes is a list");
    let mut names: Vec<&str> = processes
        .iter()
        .filter_map(|p| p["name"].as_str())
        .collect();
    names.sort_unstable();
    assert_eq!(names, ["attitude", "plant", "position"]);
    for p in processes {
        for key in [
            "name",
            "pid",
            "cycles",
            "rate_hz",
            "configured_rate_hz",
            "skipped_releases",
            "releases",
            "published",
            "rejected",
            "restarts",
            "rt",
            "instances",
        ] {
            has(p, key, "a process");
        }
        for i in p["instances"].as_array().expect("instances is a list") {
            for key in [
                "instance",
                "pid",
                "cycles",
                "published",
                "skipped_releases",
                "rejected",
                "releases",
                "samples",
                "complete",
                "recorded_until_s",
                "exit_seen_s",
                "unrecorded_ms",
            ] {
                has(i, key, "an instance");
            }
        }
        // lockstep has no release grid
        assert!(p["releases"].is_null(), "{p:#}");
    }
    for process in ["plant", "position", "attitude", "all"] {
        has(&s["latency"], process, "latency");
    }
    for (process, metric) in [
        ("plant", "end_to_end_imu"),
        ("plant", "end_to_end_camera"),
        ("position", "input_age_camera"),
        ("attitude", "response"),
        ("all", "wakeup_lateness"),
    ] {
        let m = &s["latency"][process][metric];
        for key in [
            "n",
            "p50_ns",
            "p90_ns",
            "p99_ns",
            "p99_9_ns",
            "p99_99_ns",
            "max_ns",
            "misses",
            "longest_miss_run",
        ] {
            assert!(m[key].is_u64(), "latency.{process}.{metric}.{key}: {m:#}");
        }
        for key in ["p50", "p90", "p99", "p99_9", "p99_99"] {
            let above = &m["samples_above"][key];
            assert!(
                above.is_u64(),
                "latency.{process}.{metric}.samples_above: {m:#}"
            );
        }
    }
    for key in ["eps", "position_trigger", "attitude_trigger"] {
        has(&s["config"], key, "config");
    }
    assert!(
        s["plots"]
            .as_array()
            .is_some_and(|p| p.iter().any(|f| f == "flight.png")),
        "{:#}",
        s["plots"]
    );
}

/// The numbers of a process's end line (`Driver::end_line`), by the word after each.
#[derive(Debug, PartialEq)]
struct EndLine {
    configured_hz: u64,
    cycles: u64,
    skipped: u64,
    misses: u64,
    releases: u64,
}

/// The end line of `name` in `stderr`: each field present, the numbers read.
fn end_line(stderr: &str, name: &str) -> EndLine {
    let line = stderr
        .lines()
        .find(|l| l.starts_with(&format!("{name}: ")) && l.contains("Hz configured"))
        .unwrap_or_else(|| panic!("no end line of {name} in:\n{stderr}"));
    let words: Vec<&str> = line
        .split([' ', ',', ';', '(', ')'])
        .filter(|w| !w.is_empty())
        .collect();
    let before = |label: &str| -> u64 {
        let i = words
            .iter()
            .position(|w| *w == label)
            .unwrap_or_else(|| panic!("no `{label}` in {line}"));
        words[i - 1]
            .parse()
            .unwrap_or_else(|e| panic!("`{}` before `{label}` in {line}: {e}", words[i - 1]))
    };
    for field in ["Hz measured", "deadline misses of", "deadline", "us"] {
        assert!(line.contains(field), "no `{field}` in {line}");
    }
    EndLine {
        configured_hz: before("Hz"),
        cycles: before("cycles"),
        skipped: before("skipped"),
        misses: before("deadline"),
        releases: {
            let i = words.iter().position(|w| *w == "of").expect("misses of");
            words[i + 1].parse().unwrap()
        },
    }
}

#[test]
fn a_process_run_by_hand_prints_its_rates_cycles_skipped_releases_and_misses_with_or_without_out() {
    let _lock = realtime_lock();
    let run = Run::new("hand");
    // Every 200th physics step busy-waits 600 us, over the 250 us deadline: misses to count.
    let cfg = run.config(
        "hand.toml",
        "[testing]\noverrun_loop = \"plant\"\noverrun_us = 600\noverrun_every = 200\n",
    );
    let plant = |out: Option<&std::path::Path>| {
        let mut cmd = std::process::Command::new(bin_dir().join("uav-plant"));
        cmd.args(["--run-id", &run.id, "--duration", "1", "--config"])
            .arg(&cfg);
        if let Some(dir) = out {
            cmd.arg("--out").arg(dir);
        }
        let out = run_bounded(&mut cmd, Duration::from_secs(30));
        assert_success(&out, "uav-plant by hand");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    // Without --out: the line alone, with the configured rate.
    let line = end_line(&plant(None), "plant");
    assert_eq!(line.configured_hz, 4000, "{line:?}");
    assert!(line.cycles > 0 && line.misses > 0, "{line:?}");
    // With --out: the same line, and it says what the files say.
    let dir = run.path("hand-out");
    let line = end_line(&plant(Some(&dir)), "plant");
    let text = std::fs::read_to_string(dir.join("plant.stats.json")).unwrap();
    let stats: run_files::ProcessStats = serde_json::from_str(&text).unwrap();
    assert!(stats.complete, "{stats:?}");
    assert_eq!(line.cycles, stats.counts.cycles, "{line:?} {stats:?}");
    assert_eq!(line.skipped, stats.counts.skipped_releases, "{line:?}");
    let report = uav_report::latency::read_process_report(&dir, "plant").unwrap();
    let lp = &report.loops[0];
    assert_eq!(line.misses, lp.misses, "{line:?} {lp:?}");
    assert_eq!(line.releases, lp.cycles + lp.skipped, "{line:?} {lp:?}");
    assert!(line.misses > 0 && line.misses <= line.releases, "{line:?}");
}
