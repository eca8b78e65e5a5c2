//! Pieces shared by the `stack` and `chaos` benchmarks: finding and running `uav-stack`, the
//! machine's conditions, typed reads of `summary.json` (`uav_report::run_files`), `cyclictest`'s
//! histogram output, percentiles of plain samples and the medians, ratios and tallies of paired
//! comparisons.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value, json};
use uav_report::run_files::{self, LatencyBlock, MetricSummary, Summary};

/// The stack's binaries, expected next to the running benchmark (`target/release`).
pub const STACK_BINARIES: [&str; 4] = ["uav-stack", "uav-plant", "uav-position", "uav-attitude"];

/// Path of `uav-stack` next to the current executable, or an error saying what to build.
pub fn find_stack() -> Result<PathBuf, FindStackError> {
    let exe = std::env::current_exe().map_err(|e| FindStackError::CurrentExe(e.to_string()))?;
    let dir = exe.parent().ok_or(FindStackError::NoDirectory)?;
    let missing: Vec<&'static str> = STACK_BINARIES
        .iter()
        .copied()
        .filter(|b| !dir.join(b).is_file())
        .collect();
    if missing.is_empty() {
        Ok(dir.join("uav-stack"))
    } else {
        Err(FindStackError::Missing {
            missing: missing.join(", "),
            dir: dir.to_path_buf(),
        })
    }
}

/// Why the stack's binaries were not found next to the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum FindStackError {
    #[error("current executable: {0}")]
    CurrentExe(String),
    #[error("current executable has no directory")]
    NoDirectory,
    #[error(
        "{missing} not found in {}: run `cargo build --release` first (the benchmark runs the \
         real stack binaries)",
        dir.display()
    )]
    Missing { missing: String, dir: PathBuf },
}

/// Where `name` is on `PATH`, if anywhere.
pub fn which(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// First line of `cmd args` (stdout, else stderr), trimmed; `?` if it does not run.
pub fn first_line(cmd: &Path, args: &[&str]) -> String {
    Command::new(cmd)
        .args(args)
        .output()
        .ok()
        .and_then(|o| {
            let text = if o.stdout.is_empty() {
                o.stderr
            } else {
                o.stdout
            };
            String::from_utf8_lossy(&text)
                .lines()
                .map(str::trim)
                .find(|l| !l.is_empty())
                .map(str::to_string)
        })
        .unwrap_or_else(|| "?".into())
}

/// A file's contents trimmed, `?` if unreadable.
pub fn read_trim(p: &str) -> String {
    std::fs::read_to_string(p)
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "?".into())
}

/// `/proc/loadavg`'s three load averages.
pub fn loadavg() -> String {
    read_trim("/proc/loadavg")
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

/// The machine's fixed conditions: kernel, CPU, cores, clock source, idle driver.
pub fn machine() -> Value {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "?".into());
    json!({
        "kernel": read_trim("/proc/sys/kernel/osrelease"),
        "kernel_version": read_trim("/proc/sys/kernel/version"),
        "cpu_model": model,
        "nproc": uav_runtime::rt::online_cores(),
        "clocksource": read_trim("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        "cpuidle_driver": read_trim("/sys/devices/system/cpu/cpuidle/current_driver"),
        "preempt": read_trim("/sys/kernel/debug/sched/preempt"),
    })
}

/// Markdown bullet lines of [`machine`].
pub fn machine_markdown(m: &Value) -> String {
    let s = |k: &str| {
        m[k].as_str()
            .map_or_else(|| m[k].to_string(), str::to_string)
    };
    format!(
        "* kernel: {} `{}`\n* CPU: {}, nproc {}\n* clocksource: {}, cpuidle driver: {}\n",
        s("kernel"),
        s("kernel_version"),
        s("cpu_model"),
        s("nproc"),
        s("clocksource"),
        s("cpuidle_driver")
    )
}

/// Whether this process may use `SCHED_FIFO` at `priority`: root, or an `RLIMIT_RTPRIO` soft
/// limit of at least `priority`. Returns the reason in words.
pub fn fifo_allowed(priority: i32) -> (bool, String) {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        return (true, "running as root".into());
    }
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid rlimit to write into.
    let rc = unsafe { libc::getrlimit(libc::RLIMIT_RTPRIO, &mut lim) };
    if rc != 0 {
        return (false, "getrlimit(RLIMIT_RTPRIO) failed".into());
    }
    if lim.rlim_cur >= priority as libc::rlim_t {
        (
            true,
            format!("RLIMIT_RTPRIO {} >= {priority}", lim.rlim_cur),
        )
    } else {
        (
            false,
            format!(
                "not root and RLIMIT_RTPRIO {} < {priority} (`ulimit -r`)",
                lim.rlim_cur
            ),
        )
    }
}

/// `uav-stack`'s exit status for a flight that left the sane envelope
/// (README "Exit statuses": 0 flew, 1 failed, 2 configuration, 3 diverged).
pub const STATUS_DIVERGED: i32 = 3;

/// How a `uav-stack run` ended, read from its exit status.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunEnd {
    /// Status 0: flew to the end.
    Flew,
    /// Status 3: the flight diverged. A result, not a failure: its line
    /// (`diverged at t = ...`), and the run directory is written.
    Diverged(String),
    /// Anything else: why, in one line.
    Failed(String),
}

impl RunEnd {
    /// The failure, if the run failed.
    pub fn error(&self) -> Option<String> {
        match self {
            RunEnd::Failed(e) => Some(e.clone()),
            _ => None,
        }
    }

    /// The divergence line, if the flight diverged.
    pub fn diverged(&self) -> Option<String> {
        match self {
            RunEnd::Diverged(l) => Some(l.clone()),
            _ => None,
        }
    }
}

/// How a `uav-stack run` ended (the message is its last non-empty stderr
/// line).
pub fn run_end(out: &std::io::Result<std::process::Output>) -> RunEnd {
    let o = match out {
        Err(e) => return RunEnd::Failed(format!("cannot run uav-stack: {e}")),
        Ok(o) => o,
    };
    let stderr = String::from_utf8_lossy(&o.stderr);
    let line = stderr.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
    match o.status.code() {
        Some(0) => RunEnd::Flew,
        Some(STATUS_DIVERGED) => {
            RunEnd::Diverged(line.strip_prefix("uav-stack: ").unwrap_or(line).to_string())
        }
        _ => RunEnd::Failed(format!("uav-stack {}: {line}", o.status)),
    }
}

/// A `uav-stack run` command with its common arguments.
pub fn stack_run(
    stack: &Path,
    config: &Path,
    duration_s: f64,
    out: &Path,
    run_id: &str,
) -> Command {
    let mut c = Command::new(stack);
    c.arg("run")
        .arg("--config")
        .arg(config)
        .args(["--mode", "realtime", "--duration", &format!("{duration_s}")])
        .arg("--out")
        .arg(out)
        .args(["--run-id", run_id]);
    c
}

/// Reads `<dir>/summary.json` (the error names the file and what is wrong).
pub fn read_summary(dir: &Path) -> Result<Summary, run_files::RunFileError> {
    run_files::read_summary(dir)
}

/// The `latency` block of a run: from `summary.json` if the run left one, else merged from the
/// run's `<process>.latency.json` reports if there are any, else `None`.
pub fn run_latency(dir: &Path, summary: Option<&Summary>) -> Option<LatencyBlock> {
    if let Some(s) = summary {
        return Some(s.latency.clone());
    }
    let rows = uav_report::latency::read_run(dir).ok()?;
    (!rows.is_empty()).then(|| uav_report::latency::latency_json(&rows))
}

/// `latency.<process>.<metric>` (see [`LatencyBlock::metric`]).
pub fn metric<'a>(
    latency: Option<&'a LatencyBlock>,
    process: &str,
    metric: &str,
) -> Option<&'a MetricSummary> {
    latency?.metric(process, metric)
}

/// A figure of a metric, in ns: one of [`P50`], [`P99`], [`P99_9`], [`MAX`].
pub type Figure = fn(&MetricSummary) -> u64;
pub const P50: Figure = |m| m.p.p50_ns;
pub const P99: Figure = |m| m.p.p99_ns;
pub const P99_9: Figure = |m| m.p.p99_9_ns;
pub const MAX: Figure = |m| m.p.max_ns;

/// µs from ns with a precision fitting its size; `n/a` for `None`.
pub fn us(ns: Option<u64>) -> String {
    match ns {
        None => "n/a".into(),
        Some(ns) => {
            let v = ns as f64 / 1000.0;
            if v < 10.0 {
                format!("{v:.2}")
            } else if v < 1000.0 {
                format!("{v:.1}")
            } else {
                format!("{v:.0}")
            }
        }
    }
}

/// A number with `digits` decimals, `n/a` for `None`.
pub fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.digits$}"))
}

// ---------------------------------------------------------------------------------------------
// cyclictest

/// `cyclictest -h US` output: per-thread histograms with 1 µs buckets.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cyclic {
    /// `(bucket µs, count per thread)`.
    pub buckets: Vec<(u64, Vec<u64>)>,
    /// Samples above the histogram's range, per thread.
    pub overflows: Vec<u64>,
    pub max_us: Vec<u64>,
    pub min_us: Vec<u64>,
    pub avg_us: Vec<u64>,
    pub total: Vec<u64>,
}

fn numbers(s: &str) -> Vec<u64> {
    s.split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect()
}

/// Parses the histogram that `cyclictest -q -h US` prints on exit.
pub fn parse_cyclictest(text: &str) -> Cyclic {
    let mut c = Cyclic::default();
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim();
            let after = |k: &str| rest.strip_prefix(k).map(numbers);
            if let Some(v) = after("Total:") {
                c.total = v;
            } else if let Some(v) = after("Min Latencies:") {
                c.min_us = v;
            } else if let Some(v) = after("Avg Latencies:") {
                c.avg_us = v;
            } else if let Some(v) = after("Max Latencies:") {
                c.max_us = v;
            } else if let Some(v) = after("Histogram Overflows:") {
                c.overflows = v;
            }
        } else if line.starts_with(|ch: char| ch.is_ascii_digit()) {
            let v = numbers(line);
            if v.len() >= 2 {
                c.buckets.push((v[0], v[1..].to_vec()));
            }
        }
    }
    c
}

/// Percentiles of every thread's samples together, in ns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CyclicStats {
    pub n: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p99_9_ns: u64,
    pub max_ns: u64,
    /// Samples at least 1 ms late.
    pub over_1ms: u64,
    pub overflows: u64,
}

impl Cyclic {
    /// Merged over the threads. A quantile that falls among the overflows (beyond the
    /// histogram's range) is given as the largest latency seen.
    pub fn stats(&self) -> Option<CyclicStats> {
        let hist: u64 = self.buckets.iter().flat_map(|(_, c)| c).sum();
        let overflows: u64 = self.overflows.iter().sum();
        let n = hist + overflows;
        if n == 0 {
            return None;
        }
        let max_us = self
            .max_us
            .iter()
            .copied()
            .max()
            .or_else(|| {
                self.buckets
                    .iter()
                    .rev()
                    .find(|(_, c)| c.iter().any(|&x| x > 0))
                    .map(|(b, _)| *b)
            })
            .unwrap_or(0);
        let q = |f: f64| {
            let rank = ((f * n as f64).ceil() as u64).max(1);
            let mut seen = 0;
            for (b, c) in &self.buckets {
                seen += c.iter().sum::<u64>();
                if seen >= rank {
                    return b * 1000;
                }
            }
            max_us * 1000
        };
        let over_1ms = self
            .buckets
            .iter()
            .filter(|(b, _)| *b >= 1000)
            .flat_map(|(_, c)| c)
            .sum::<u64>()
            + overflows;
        Some(CyclicStats {
            n,
            p50_ns: q(0.5),
            p99_ns: q(0.99),
            p99_9_ns: q(0.999),
            max_ns: max_us * 1000,
            over_1ms,
            overflows,
        })
    }
}

impl Cyclic {
    /// Every thread's samples in one histogram (ns; overflows recorded at the largest latency
    /// seen), for percentile plots beside ours.
    pub fn histogram(&self) -> hdrhistogram::Histogram<u64> {
        let mut h = uav_runtime::latency::new_histogram();
        for (b, c) in &self.buckets {
            let n: u64 = c.iter().sum();
            if n > 0 {
                let _ = h.record_n(b * 1000, n);
            }
        }
        let over: u64 = self.overflows.iter().sum();
        if over > 0 {
            let max = self.max_us.iter().copied().max().unwrap_or(0);
            let _ = h.record_n(max * 1000, over);
        }
        h
    }
}

// ---------------------------------------------------------------------------------------------
// Plain samples

/// Nearest-rank percentiles (p50, p90, p99, max) of `v`; `None` if empty.
pub fn percentiles(v: &[f64]) -> Option<[f64; 4]> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let q = |f: f64| s[((f * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    Some([q(0.5), q(0.9), q(0.99), s[s.len() - 1]])
}

// ---------------------------------------------------------------------------------------------
// Paired comparisons

/// Median of `v` (the mean of the middle two for an even count), non-finite values left out;
/// `None` if nothing is left.
pub fn median(v: &[f64]) -> Option<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    })
}

/// `a / b` as a table cell: `0.42×`; `both 0` when both are zero, `∞ (b = 0)` when only `b` is,
/// `n/a` when either is missing.
pub fn ratio_cell(a: Option<f64>, b: Option<f64>) -> String {
    match (a, b) {
        (Some(a), Some(b)) if a.is_finite() && b.is_finite() => {
            if b == 0.0 {
                if a == 0.0 {
                    "both 0".into()
                } else {
                    "∞ (b = 0)".into()
                }
            } else {
                let r = a / b;
                if r < 10.0 {
                    format!("{r:.2}×")
                } else {
                    format!("{r:.0}×")
                }
            }
        }
        _ => "n/a".into(),
    }
}

/// How the pairs `(a, b)` of a paired comparison fell: how many with `a` below, equal to and
/// above `b`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PairTally {
    pub below: usize,
    pub equal: usize,
    pub above: usize,
}

/// Tallies the pairs `(a, b)` (pairs with a non-finite member are left out).
pub fn pair_tally(pairs: &[(f64, f64)]) -> PairTally {
    let mut t = PairTally::default();
    for &(a, b) in pairs.iter().filter(|(a, b)| a.is_finite() && b.is_finite()) {
        match a.total_cmp(&b) {
            std::cmp::Ordering::Less => t.below += 1,
            std::cmp::Ordering::Equal => t.equal += 1,
            std::cmp::Ordering::Greater => t.above += 1,
        }
    }
    t
}

/// The `SCHED_FIFO` priority a process's real-time lines say was applied
/// (`"plant: rt: SCHED_FIFO 50 applied"` → 50); `None` if none was.
pub fn fifo_priority_applied(rt: &[String]) -> Option<u32> {
    rt.iter().find_map(|l| {
        let rest = l.split_once("SCHED_FIFO ")?.1.strip_suffix(" applied")?;
        rest.parse().ok()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "# /dev/cpu_dma_latency set to 0us\n\
        000000 000000\t000000\n\
        000020 000004\t000001\n\
        000021 000005\t000007\n\
        000090 000000\t000001\n\
        001500 000001\t000000\n\
        # Total: 000000011 000000010\n\
        # Min Latencies: 00020 00020\n\
        # Avg Latencies: 00150 00025\n\
        # Max Latencies: 01500 12000\n\
        # Histogram Overflows: 00001 00001\n\
        # Histogram Overflow at cycle number:\n\
        # Thread 0: 00007\n\
        # Thread 1: 00003\n";

    #[test]
    fn cyclictest_histogram_output_parses_into_merged_percentiles() {
        let c = parse_cyclictest(SAMPLE);
        assert_eq!(c.buckets.len(), 5);
        assert_eq!(c.buckets[1], (20, vec![4, 1]));
        assert_eq!(c.total, vec![11, 10]);
        assert_eq!(c.max_us, vec![1500, 12000]);
        assert_eq!(c.overflows, vec![1, 1]);
        let s = c.stats().unwrap();
        // 5 + 12 + 1 + 1 in range, 2 overflows
        assert_eq!(s.n, 21);
        assert_eq!(s.p50_ns, 21_000);
        assert_eq!(s.p99_ns, 12_000_000, "beyond the range: the largest seen");
        assert_eq!(s.max_ns, 12_000_000);
        assert_eq!(s.over_1ms, 3);
        assert_eq!(parse_cyclictest("").stats(), None);
    }

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentiles(&v), Some([50.0, 90.0, 99.0, 100.0]));
        assert_eq!(percentiles(&[]), None);
        assert_eq!(percentiles(&[3.0]), Some([3.0; 4]));
    }

    #[test]
    fn status_3_is_a_diverged_flight_not_a_failure() {
        use std::os::unix::process::ExitStatusExt;
        let out = |code: i32, stderr: &str| {
            Ok(std::process::Output {
                status: std::process::ExitStatus::from_raw(code << 8),
                stdout: Vec::new(),
                stderr: stderr.as_bytes().to_vec(),
            })
        };
        assert_eq!(run_end(&out(0, "")), RunEnd::Flew);
        let line = "diverged at t = 3.215 s: speed 1.2e2 m/s beyond 100 m/s";
        let d = run_end(&out(3, &format!("uav-stack: {line}\n")));
        assert_eq!(d, RunEnd::Diverged(line.into()));
        assert_eq!(d.error(), None);
        let f = run_end(&out(1, "uav-stack: uav-plant stopped\n"));
        assert!(f.error().unwrap().contains("uav-plant stopped"), "{f:?}");
        assert_eq!(f.diverged(), None);
    }

    #[test]
    fn latency_metrics_are_found_by_metric_or_loop_and_metric() {
        let figures = |p50_ns| MetricSummary {
            p: uav_report::latency::Percentiles {
                n: 1,
                p50_ns,
                p90_ns: 0,
                p99_ns: 0,
                p99_9_ns: 0,
                p99_99_ns: 0,
                max_ns: 0,
            },
            samples_above: Default::default(),
            misses: 0,
            longest_miss_run: 0,
        };
        let mut plant = std::collections::BTreeMap::new();
        plant.insert("wakeup_lateness".to_string(), figures(5));
        plant.insert("physics.execution".to_string(), figures(7));
        let mut l = LatencyBlock::default();
        l.0.insert("plant".into(), plant);
        let p50 = |m: Option<&MetricSummary>| m.map(P50);
        assert_eq!(p50(metric(Some(&l), "plant", "wakeup_lateness")), Some(5));
        assert_eq!(p50(metric(Some(&l), "plant", "execution")), Some(7));
        assert_eq!(p50(metric(Some(&l), "attitude", "execution")), None);
        assert_eq!(p50(metric(None, "plant", "execution")), None);
        assert_eq!(us(None), "n/a");
        assert_eq!(us(Some(22_500)), "22.5");
    }

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[7.0]), Some(7.0));
        assert_eq!(median(&[f64::NAN, 5.0, 1.0]), Some(3.0), "NaN left out");
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[f64::NAN]), None);
    }

    #[test]
    fn ratios_say_when_a_side_is_zero_or_missing() {
        assert_eq!(ratio_cell(Some(1.0), Some(4.0)), "0.25×");
        assert_eq!(ratio_cell(Some(30.0), Some(2.0)), "15×");
        assert_eq!(ratio_cell(Some(0.0), Some(0.0)), "both 0");
        assert_eq!(ratio_cell(Some(3.0), Some(0.0)), "∞ (b = 0)");
        assert_eq!(ratio_cell(Some(0.0), Some(3.0)), "0.00×");
        assert_eq!(ratio_cell(None, Some(3.0)), "n/a");
        assert_eq!(ratio_cell(Some(f64::NAN), Some(3.0)), "n/a");
    }

    #[test]
    fn pairs_are_tallied_below_equal_above() {
        let t = pair_tally(&[
            (1.0, 2.0),
            (2.0, 2.0),
            (3.0, 2.0),
            (0.0, 5.0),
            (f64::NAN, 1.0),
        ]);
        assert_eq!(
            t,
            PairTally {
                below: 2,
                equal: 1,
                above: 1
            }
        );
    }

    #[test]
    fn the_applied_fifo_priority_is_read_from_the_rt_lines() {
        let lines = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let applied = lines(&[
            "position: rt: pin to core 0 applied",
            "position: rt: SCHED_FIFO 48 applied",
        ]);
        assert_eq!(fifo_priority_applied(&applied), Some(48));
        let refused = lines(&["plant: rt: SCHED_FIFO 50 refused (EPERM)"]);
        assert_eq!(fifo_priority_applied(&refused), None);
        assert_eq!(fifo_priority_applied(&[]), None);
    }
}
