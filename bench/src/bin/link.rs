//! What crossing the zenoh link costs, side by side: the same real-time flight on one host
//! (one domain, shared memory only) and split in two domains bridged over 127.0.0.1 (`uav-stack
//! run --only plant --link-listen` and `--only controllers --link-connect`), alternating.
//!
//! ```text
//! cargo build --release && cargo run --release -p uav-bench --bin link -- [--reps 3]
//!     [--duration 10] [--config F] [--out results]
//! ```
//!
//! Writes `<out>/link/report.md` and `report.json`.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use clap::Parser;
use serde_json::{Value, json};
use uav_bench::args::at_least_one;
use uav_bench::stackbench as sb;
use uav_report::run_files::Summary;

/// The link's cost, side by side: --reps pairs of the same real-time flight, on one host and
/// bridged between two iceoryx2 domains over zenoh on 127.0.0.1 (the plant in one, the
/// controllers in the other; each half records in its own directory), alternating so that
/// host noise hits both alike. The report gives, per input and end-to-end latency histogram
/// (the loops' own, in the same files as any run), the median over the runs of p50, p99, p99.9
/// and max on one host and bridged, the ratio of the p50s, how many hops of the link each
/// crosses, each loop's delay margin (`verdict.stability.delay_margins`: the delay the sampled
/// loop tolerates, and how many of the run's delays exceeded it), the misses, the final error,
/// and the machine's conditions. On one machine the two halves share `CLOCK_MONOTONIC`, so the
/// ages are exact. Needs the stack's binaries and `uav-link` next to this one.
#[derive(Debug, Clone, Parser)]
#[command(name = "link", args_override_self = true)]
struct Args {
    /// Pairs of runs (at least 1); the report gives medians.
    #[arg(long, value_name = "N", default_value_t = 3, value_parser = at_least_one::<u32>)]
    reps: u32,
    /// Simulated seconds of each flight (at least 1).
    #[arg(long, value_name = "S", default_value_t = 10, value_parser = at_least_one::<u32>)]
    duration: u32,
    /// Configuration flown (default: the stack's defaults).
    #[arg(long, value_name = "F")]
    config: Option<PathBuf>,
    /// Where the report goes (`<out>/link/`).
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
}

/// The histograms compared: (process, metric, which half records it, link hops it crosses).
const METRICS: [(&str, &str, Half, u32); 6] = [
    ("attitude", "input_age_imu", Half::Controllers, 1),
    ("plant", "input_age_actuator", Half::Plant, 1),
    ("plant", "end_to_end_imu", Half::Plant, 2),
    ("position", "input_age_camera", Half::Controllers, 1),
    ("attitude", "input_age_setpoint", Half::Controllers, 0),
    ("plant", "end_to_end_camera", Half::Plant, 2),
];

#[derive(Debug, Clone, Copy, PartialEq)]
enum Half {
    Plant,
    Controllers,
}

/// One pair's summaries: the one-host run, and the bridged run's two halves.
struct Pair {
    one_host: Result<Summary, String>,
    plant: Result<Summary, String>,
    controllers: Result<Summary, String>,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port on 127.0.0.1")
}

fn summary_or_why(out: std::io::Result<Output>, dir: &Path) -> Result<Summary, String> {
    match sb::run_end(&out) {
        sb::RunEnd::Flew => sb::read_summary(dir).map_err(|e| e.to_string()),
        sb::RunEnd::Diverged(why) | sb::RunEnd::Failed(why) => Err(why),
    }
}

fn base(stack: &Path, a: &Args, dir: &Path, run_id: &str) -> Command {
    let mut c = Command::new(stack);
    c.arg("run")
        .args(["--duration", &a.duration.to_string(), "--run-id", run_id])
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let Some(f) = &a.config {
        c.arg("--config").arg(f);
    }
    c
}

fn fly_pair(stack: &Path, a: &Args, runs: &Path, i: u32) -> Pair {
    let tag = format!("lb{}{i}", std::process::id() % 10_000);
    let dir = runs.join(format!("{i:02}-one-host"));
    let one_host = summary_or_why(base(stack, a, &dir, &format!("{tag}a")).output(), &dir);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (pdir, cdir) = (
        runs.join(format!("{i:02}-bridged-plant")),
        runs.join(format!("{i:02}-bridged-controllers")),
    );
    let id = format!("{tag}b");
    let half = |domain: &str, which: &str, flag: &str, dir: &Path| {
        let mut c = base(stack, a, dir, &id);
        c.args(["--domain", domain, "--only", which, flag, &endpoint]);
        c.spawn()
    };
    // The controllers first: the plant's first samples then find them.
    let controllers = half("lbc", "controllers", "--link-connect", &cdir);
    let plant = half("lbp", "plant", "--link-listen", &pdir);
    let plant = summary_or_why(plant.and_then(|c| c.wait_with_output()), &pdir);
    let controllers = summary_or_why(controllers.and_then(|c| c.wait_with_output()), &cdir);
    Pair {
        one_host,
        plant,
        controllers,
    }
}

/// `(p50, p99, p99.9, max)` in ns of a metric of a summary.
fn figures(s: &Summary, process: &str, metric: &str) -> Option<[u64; 4]> {
    let m = s.latency.metric(process, metric)?;
    (m.p.n > 0).then(|| [sb::P50(m), sb::P99(m), sb::P99_9(m), sb::MAX(m)])
}

/// The median over the runs of each of the four figures.
fn medians(v: &[[u64; 4]]) -> Option<[f64; 4]> {
    let col = |k: usize| sb::median(&v.iter().map(|f| f[k] as f64).collect::<Vec<_>>());
    Some([col(0)?, col(1)?, col(2)?, col(3)?])
}

fn cell(m: Option<[f64; 4]>) -> String {
    m.map_or("n/a".into(), |m| {
        m.map(|ns| sb::us(Some(ns as u64))).join(" / ")
    })
}

fn main() {
    let a = Args::parse();
    let stack = sb::find_stack().unwrap_or_else(|e| {
        eprintln!("link: {e}");
        std::process::exit(1)
    });
    if !stack.with_file_name("uav-link").is_file() {
        eprintln!("link: uav-link not found next to uav-stack: run `cargo build --release` first");
        std::process::exit(1);
    }
    let out = a.out.join("link");
    let runs = out.join("runs");
    let _ = std::fs::remove_dir_all(&runs);
    std::fs::create_dir_all(&runs).expect("the report directory");
    let load_before = sb::loadavg();
    let pairs: Vec<Pair> = (0..a.reps)
        .map(|i| {
            eprintln!("pair {} of {}", i + 1, a.reps);
            fly_pair(&stack, &a, &runs, i)
        })
        .collect();
    let load_after = sb::loadavg();

    let ok = |r: &Result<Summary, String>| r.as_ref().ok().cloned();
    let one: Vec<Summary> = pairs.iter().filter_map(|p| ok(&p.one_host)).collect();
    let halves = |h: Half| -> Vec<Summary> {
        pairs
            .iter()
            .filter_map(|p| {
                ok(if h == Half::Plant {
                    &p.plant
                } else {
                    &p.controllers
                })
            })
            .collect()
    };
    let (plants, controllers) = (halves(Half::Plant), halves(Half::Controllers));
    let mut md = format!(
        "# The zenoh link's cost: one host against two domains bridged over 127.0.0.1\n\n\
         {} pairs of `uav-stack run --duration {}` ({}), alternating: on one host, and split \
         (`--only plant --link-listen`, `--only controllers --link-connect`, two iceoryx2 \
         domains, the same run id). Latency histograms as every run writes them (µs, median \
         over the runs of p50 / p99 / p99.9 / max); hops: how many times the path crosses the \
         link. Flew: {} / {} one host, {} / {} bridged (plant half), {} / {} (controllers \
         half).\n\n\
         | histogram | hops | one host | bridged | bridged / one host (p50) |\n\
         |---|---:|---:|---:|---:|\n",
        a.reps,
        a.duration,
        a.config
            .as_ref()
            .map_or("default configuration".into(), |f| f.display().to_string()),
        one.len(),
        a.reps,
        plants.len(),
        a.reps,
        controllers.len(),
        a.reps
    );
    let mut rows = Vec::new();
    for (process, metric, half, hops) in METRICS {
        let here: Vec<[u64; 4]> = one
            .iter()
            .filter_map(|s| figures(s, process, metric))
            .collect();
        let bridged_runs = if half == Half::Plant {
            &plants
        } else {
            &controllers
        };
        let there: Vec<[u64; 4]> = bridged_runs
            .iter()
            .filter_map(|s| figures(s, process, metric))
            .collect();
        let (h, t) = (medians(&here), medians(&there));
        md.push_str(&format!(
            "| `{process}.{metric}` | {hops} | {} | {} | {} |\n",
            cell(h),
            cell(t),
            sb::ratio_cell(t.map(|m| m[0]), h.map(|m| m[0]))
        ));
        rows.push(json!({
            "process": process, "metric": metric, "hops": hops,
            "one_host_ns": h, "bridged_ns": t,
        }));
    }
    // Delay margins: the sampled loop's tolerance against the run's measured delays.
    md.push_str(
        "\n## Delay margins (the sampled-data analysis of `certify`)\n\n\
         | loop | run | tolerated (ms) | max measured (ms) | delays over it | of |\n\
         |---|---|---:|---:|---:|---:|\n",
    );
    let mut margins = Vec::new();
    for (what, runs) in [
        ("one host", &one),
        ("bridged, plant half", &plants),
        ("bridged, controllers half", &controllers),
    ] {
        for s in runs.iter() {
            for d in &s.verdict.stability.delay_margins {
                md.push_str(&format!(
                    "| {} | {what} | {} | {:.3} | {} | {} |\n",
                    d.loop_name,
                    sb::num(d.tolerated_ms, 3),
                    d.max_ms,
                    d.over,
                    d.samples
                ));
                margins.push(json!({"run": what, "margin": d}));
            }
        }
    }
    md.push_str("\n## Runs\n\n| pair | one host | bridged plant | bridged controllers |\n|---:|---|---|---|\n");
    let res = |r: &Result<Summary, String>| match r {
        Ok(s) => format!(
            "flew, final error {:.2} mm, {} restarts",
            s.final_position_error_m * 1e3,
            s.restarts
        ),
        Err(e) => format!("**failed**: {e}"),
    };
    for (i, p) in pairs.iter().enumerate() {
        md.push_str(&format!(
            "| {i} | {} | {} | {} |\n",
            res(&p.one_host),
            res(&p.plant),
            res(&p.controllers)
        ));
    }
    let machine = sb::machine();
    md.push_str("\n## Machine\n\n");
    md.push_str(&sb::machine_markdown(&machine));
    md.push_str(&format!(
        "* load average before: {load_before}; after: {load_after}\n"
    ));
    let report: Value = json!({
        "reps": a.reps, "duration_s": a.duration, "config": a.config,
        "metrics": rows, "delay_margins": margins,
        "machine": machine, "loadavg_before": load_before, "loadavg_after": load_after,
    });
    uav_bench::write_report(&out, &md, &report);
}
