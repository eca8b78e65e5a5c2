//! The latency files of a run: each process's histograms as HdrHistogram V2 interval logs and
//! `.hgrm` percentile files with its `<process>.latency.json`, and the merge of a run directory
//! into `latency.md` and the `latency` block of `summary.json`. The histograms themselves are
//! recorded in the loops by `uav_runtime::latency`.
//!
//! # Files
//!
//! [`write_process_report`] writes, for each loop and metric, `<dir>/<process>.<loop>.<metric>.hlog`
//! (an HdrHistogram interval log with one interval for the whole run, V2 deflate-compressed,
//! base64) and `.hgrm` (the four-column percentile distribution `Value Percentile TotalCount
//! 1/(1-Percentile)` that HdrHistogram's plotter reads, values in microseconds, as its last
//! footer line says: `#[Unit = us, Recorded in = ns, Value unit ratio = 1000]`), and
//! `<dir>/<process>.latency.json`. [`merge_run`] turns a run directory into `latency.md` and the
//! `latency` block of `summary.json`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{self, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use base64::Engine as _;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::interval_log::{
    IntervalLogHistogram, IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, Tag,
};
use hdrhistogram::serialization::{Deserializer, V2DeflateSerializer};
use serde::{Deserialize, Serialize};

use crate::run_files::{
    LatencyBlock, LoopReport, MetricReport, MetricSummary, ProcessLatencyReport, read_json,
    write_atomically, write_json,
};
use uav_runtime::latency::{HIST_SIGFIG, LoopTimer, new_histogram};

/// `.hgrm` values are divided by this (ns to µs), as HdrHistogram's "value unit ratio".
pub const HGRM_UNIT_RATIO: f64 = 1000.0;
/// The unit of `.hgrm` values, as their last footer line states it (ASCII, for any reader).
pub const HGRM_UNIT: &str = "us";
/// Percentile ticks per half distance in `.hgrm` files (HdrHistogram's default).
pub const HGRM_TICKS_PER_HALF: u32 = 5;

// Serialisation

/// Percentiles of a histogram as stored in the JSON summaries (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Percentiles {
    pub n: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p99_9_ns: u64,
    pub p99_99_ns: u64,
    pub max_ns: u64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Percentiles {
        let q = |x| {
            if h.is_empty() {
                0
            } else {
                h.value_at_quantile(x)
            }
        };
        Percentiles {
            n: h.len(),
            p50_ns: q(0.5),
            p90_ns: q(0.9),
            p99_ns: q(0.99),
            p99_9_ns: q(0.999),
            p99_99_ns: q(0.9999),
            max_ns: if h.is_empty() { 0 } else { h.max() },
        }
    }
}

/// Below this many samples above it, a percentile is the worst few samples rather than an
/// estimate of the tail: the p99.9 of 752 samples has less than one above it.
pub const FEW_SAMPLES_ABOVE: u64 = 10;

/// How many samples of a histogram lie above each of its [`Percentiles`] (above the value's
/// bucket). A count under [`FEW_SAMPLES_ABOVE`] marks the percentile as resting on few samples
/// (`*` in `latency.md`, a pale curve in the plots).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplesAbove {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p99_9: u64,
    pub p99_99: u64,
}

impl SamplesAbove {
    pub fn of(h: &Histogram<u64>) -> SamplesAbove {
        let p = Percentiles::of(h);
        let above = |v: u64| {
            if h.is_empty() {
                0
            } else {
                h.len() - h.count_between(0, v)
            }
        };
        SamplesAbove {
            p50: above(p.p50_ns),
            p90: above(p.p90_ns),
            p99: above(p.p99_ns),
            p99_9: above(p.p99_9_ns),
            p99_99: above(p.p99_99_ns),
        }
    }

    /// In the order p50, p90, p99, p99.9, p99.99: whether each rests on few samples.
    pub fn few(&self) -> [bool; 5] {
        [self.p50, self.p90, self.p99, self.p99_9, self.p99_99].map(|n| n < FEW_SAMPLES_ABOVE)
    }
}

fn invalid(msg: impl Into<String>) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, msg.into())
}

/// The header of an interval log: a comment naming it, and `StartTime` and `BaseTime` both at
/// `base` (interval start times count from there).
fn interval_log_header(tag: &str, base: SystemTime) -> io::Result<Vec<u8>> {
    let mut buf = Vec::new();
    let mut ser = V2DeflateSerializer::new();
    IntervalLogWriterBuilder::new()
        .add_comment(&format!("uav-rt {tag}: values in ns"))
        .with_start_time(base)
        .with_base_time(base)
        .begin_log_with(&mut buf, &mut ser)?;
    Ok(buf)
}

/// One interval's line: `Tag=<tag>,<start s>,<duration s>,<max ns>,<V2 deflate base64>`.
fn interval_line(
    ser: &mut V2DeflateSerializer,
    h: &Histogram<u64>,
    tag: &str,
    start: Duration,
    duration: Duration,
) -> io::Result<Vec<u8>> {
    let mut buf = Vec::new();
    // A builder with nothing configured writes no header: only the interval's line.
    let mut w = IntervalLogWriterBuilder::new().begin_log_with(&mut buf, ser)?;
    let t = Tag::new(tag).ok_or_else(|| invalid(format!("bad tag `{tag}`")))?;
    w.write_histogram(h, start, duration, Some(t))
        .map_err(|e| invalid(format!("{e:?}")))?;
    Ok(buf)
}

/// An HdrHistogram interval log holding `h` as one interval of `duration` starting at 0 (after
/// the BaseTime, the Unix epoch), tagged `tag` (no spaces, commas or colons), V2
/// deflate-compressed, base64.
pub fn to_interval_log(h: &Histogram<u64>, tag: &str, duration: Duration) -> io::Result<String> {
    let mut text = interval_log_header(tag, std::time::UNIX_EPOCH)?;
    let mut ser = V2DeflateSerializer::new();
    text.extend(interval_line(&mut ser, h, tag, Duration::ZERO, duration)?);
    String::from_utf8(text).map_err(|e| invalid(e.to_string()))
}

/// An interval log being written as a loop runs: created with its header, then one line per
/// interval, each line in one `write` so that a killed process never leaves half a line.
pub struct IntervalLogFile {
    file: std::fs::File,
    ser: V2DeflateSerializer,
    tag: String,
}

impl IntervalLogFile {
    /// Creates (or truncates) `path` for the histograms tagged `tag`, interval times counted
    /// from `base` (wall clock).
    pub fn create(path: &Path, tag: &str, base: SystemTime) -> io::Result<IntervalLogFile> {
        let mut file = std::fs::File::create(path)?;
        file.write_all(&interval_log_header(tag, base)?)?;
        Ok(IntervalLogFile {
            file,
            ser: V2DeflateSerializer::new(),
            tag: tag.to_string(),
        })
    }

    /// Appends `h` as the interval `[start, start + duration)` after the base time.
    pub fn append(
        &mut self,
        h: &Histogram<u64>,
        start: Duration,
        duration: Duration,
    ) -> io::Result<()> {
        let line = interval_line(&mut self.ser, h, &self.tag, start, duration)?;
        self.file.write_all(&line)
    }
}

fn decode(ih: &IntervalLogHistogram<'_>) -> io::Result<Histogram<u64>> {
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(ih.encoded_histogram())
        .map_err(|e| invalid(format!("base64: {e}")))?;
    Deserializer::new()
        .deserialize(&mut io::Cursor::new(bytes))
        .map_err(|e| invalid(format!("histogram: {e:?}")))
}

/// The intervals of an interval log: `(start after the base time, duration, histogram)` each.
pub fn intervals_of(text: &str) -> io::Result<Vec<(Duration, Duration, Histogram<u64>)>> {
    let mut out = Vec::new();
    for entry in IntervalLogIterator::new(text.as_bytes()) {
        match entry.map_err(|e| invalid(format!("interval log: {e:?}")))? {
            LogEntry::Interval(ih) => {
                out.push((ih.start_timestamp(), ih.duration(), decode(&ih)?));
            }
            LogEntry::StartTime(_) | LogEntry::BaseTime(_) => {}
        }
    }
    Ok(out)
}

/// The sum (exact `add`) of all the intervals of a log, empty if it has none yet (a process
/// killed before its first interval was written).
pub fn sum_of_intervals(text: &str) -> io::Result<Histogram<u64>> {
    let mut sum = new_histogram();
    for (_, _, h) in intervals_of(text)? {
        sum.add(h).map_err(|e| invalid(format!("add: {e:?}")))?;
    }
    Ok(sum)
}

/// Reads an interval log back: the sum (exact `add`) of all its intervals; an error if it has
/// none.
pub fn from_interval_log(text: &str) -> io::Result<Histogram<u64>> {
    if intervals_of(text)?.is_empty() {
        return Err(invalid("interval log has no histogram"));
    }
    sum_of_intervals(text)
}

/// HdrHistogram's sub-bucket count for [`HIST_SIGFIG`]: the next power of two of `2 * 10^sigfig`.
fn sub_bucket_count() -> u32 {
    (2.0 * 10f64.powi(HIST_SIGFIG as i32)).log2().ceil().exp2() as u32
}

/// The `.hgrm` percentile distribution of `h` (HdrHistogram's `outputPercentileDistribution`
/// with 5 ticks per half distance and values in µs).
pub fn to_hgrm(h: &Histogram<u64>) -> String {
    let r = HGRM_UNIT_RATIO;
    let mut s = String::new();
    let _ = write!(
        s,
        "{:>12} {:>14} {:>10} {:>14}\n\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    let mut total = 0u64;
    if !h.is_empty() {
        for v in h.iter_quantiles(HGRM_TICKS_PER_HALF) {
            total += v.count_since_last_iteration();
            let value = v.value_iterated_to() as f64 / r;
            let q = v.quantile_iterated_to();
            if q < 1.0 {
                let _ = writeln!(
                    s,
                    "{value:12.3} {q:2.12} {total:10} {:14.2}",
                    1.0 / (1.0 - q)
                );
            } else {
                let _ = writeln!(s, "{value:12.3} {q:2.12} {total:10}");
            }
        }
    }
    let (mean, sd, max) = if h.is_empty() {
        (0.0, 0.0, 0.0)
    } else {
        (h.mean() / r, h.stdev() / r, h.max() as f64 / r)
    };
    let _ = writeln!(s, "#[Mean    = {mean:12.3}, StdDeviation   = {sd:12.3}]");
    let _ = writeln!(
        s,
        "#[Max     = {max:12.3}, Total count    = {:12}]",
        h.len()
    );
    let _ = writeln!(
        s,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        sub_bucket_count()
    );
    // The unit, in the footer's style: HdrHistogram's own files start with the column header
    // line, and plotters skip `#` lines.
    let _ = writeln!(
        s,
        "#[Unit    = {HGRM_UNIT:>12}, Recorded in    = {:>12}, Value unit ratio = {r}]",
        "ns"
    );
    s
}

/// One row of a `.hgrm` file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HgrmRow {
    /// µs.
    pub value: f64,
    /// Quantile, 0..=1.
    pub percentile: f64,
    pub total_count: u64,
    /// `1/(1-Percentile)`; `None` on the last row (percentile 1).
    pub inverse: Option<f64>,
}

/// A parsed `.hgrm` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Hgrm {
    pub rows: Vec<HgrmRow>,
    pub mean: f64,
    pub std_deviation: f64,
    pub max: f64,
    pub total_count: u64,
    pub buckets: u64,
    pub sub_buckets: u64,
    /// Unit of the values (`us`), from the footer's `Unit`.
    pub unit: String,
    /// Recorded values per unit (1000: ns to µs), from the footer's `Value unit ratio`.
    pub unit_ratio: f64,
}

fn footer_fields(line: &str) -> Vec<(String, String)> {
    line.trim_start_matches("#[")
        .trim_end_matches(']')
        .split(',')
        .filter_map(|kv| {
            let (k, v) = kv.split_once('=')?;
            Some((k.trim().to_string(), v.trim().to_string()))
        })
        .collect()
}

/// Parses a `.hgrm` file: the header line, rows of four columns (three on the last row), and
/// the four footer lines (HdrHistogram's three, then the unit's). Strict: any other line is an error.
pub fn parse_hgrm(text: &str) -> io::Result<Hgrm> {
    let mut out = Hgrm {
        rows: Vec::new(),
        mean: f64::NAN,
        std_deviation: f64::NAN,
        max: f64::NAN,
        total_count: 0,
        buckets: 0,
        sub_buckets: 0,
        unit: String::new(),
        unit_ratio: f64::NAN,
    };
    let mut header = false;
    let mut footers = 0;
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        let bad = |what: &str| invalid(format!("hgrm line {}: {what}: `{line}`", i + 1));
        if t.is_empty() {
            continue;
        }
        if t.starts_with("#[") {
            for (k, v) in footer_fields(t) {
                let f = || v.parse::<f64>().map_err(|_| bad("number"));
                let n = || v.parse::<u64>().map_err(|_| bad("count"));
                match k.as_str() {
                    "Mean" => out.mean = f()?,
                    "StdDeviation" => out.std_deviation = f()?,
                    "Max" => out.max = f()?,
                    "Total count" => out.total_count = n()?,
                    "Buckets" => out.buckets = n()?,
                    "SubBuckets" => out.sub_buckets = n()?,
                    "Unit" => out.unit = v.clone(),
                    "Recorded in" => {}
                    "Value unit ratio" => out.unit_ratio = f()?,
                    _ => return Err(bad("unknown footer field")),
                }
            }
            footers += 1;
            continue;
        }
        let cols: Vec<&str> = t.split_whitespace().collect();
        if cols == ["Value", "Percentile", "TotalCount", "1/(1-Percentile)"] {
            header = true;
            continue;
        }
        if !header || footers > 0 || !(cols.len() == 3 || cols.len() == 4) {
            return Err(bad("not a four-column row"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("number"));
        out.rows.push(HgrmRow {
            value: num(cols[0])?,
            percentile: num(cols[1])?,
            total_count: cols[2].parse().map_err(|_| bad("count"))?,
            inverse: if cols.len() == 4 {
                Some(num(cols[3])?)
            } else {
                None
            },
        });
    }
    if !header || footers != 4 {
        return Err(invalid("hgrm: missing header or footer"));
    }
    Ok(out)
}

/// Exact merge of histograms (HdrHistogram `add`): the same metric from several processes.
pub fn merge<'a>(hists: impl IntoIterator<Item = &'a Histogram<u64>>) -> Histogram<u64> {
    let mut sum = new_histogram();
    for h in hists {
        sum.add(h).expect("histograms of the same bounds add");
    }
    sum
}

// ---------------------------------------------------------------------------------------------
// Reports

/// File stem of one metric: `<process>.<loop>.<metric>`.
pub fn metric_stem(process: &str, loop_name: &str, metric: &str) -> String {
    format!("{process}.{loop_name}.{metric}")
}

/// Path of a process's JSON summary: `<dir>/<process>.latency.json`.
pub fn process_json_path(dir: &Path, process: &str) -> PathBuf {
    dir.join(format!("{process}.latency.json"))
}

/// Writes the timing report of process `process` in one go: for every loop and metric
/// `<dir>/<process>.<loop>.<metric>.hlog` (one interval of `duration`, the time the loops ran) and
/// `.hgrm`, and `<dir>/<process>.latency.json` (a [`ProcessLatencyReport`], see
/// [`write_report_files`]). Returns the report.
pub fn write_process_report(
    dir: &Path,
    process: &str,
    loops: &[&LoopTimer],
    duration: Duration,
) -> io::Result<ProcessLatencyReport> {
    std::fs::create_dir_all(dir)?;
    for lt in loops {
        for m in lt.metrics() {
            let stem = metric_stem(process, lt.name(), &m.name);
            let text = to_interval_log(&m.hist, &stem, duration)?;
            std::fs::write(dir.join(format!("{stem}.hlog")), text)?;
        }
    }
    write_report_files(dir, process, loops, duration)
}

/// Writes what a process's report has besides its interval logs (which are kept as the loop
/// runs, see [`IntervalLogFile`]): for every loop and metric `<dir>/<process>.<loop>.<metric>.hgrm`,
/// and `<dir>/<process>.latency.json` (a [`ProcessLatencyReport`]), each through a temporary
/// file so that a reader (or a kill) never sees half of one:
///
/// ```text
/// { "process": .., "loops": [ { "loop": .., "period_ns", "deadline_ns", "cycles",
///   "published", "skipped", "first_release_ns", "last_release_ns", "misses",
///   "longest_miss_run", "duration_ns",
///   "metrics": { "<metric>": { "n", "p50_ns", "p90_ns", "p99_ns", "p99_9_ns", "p99_99_ns",
///   "max_ns", "misses", "longest_miss_run", "skipped", "hlog", "hgrm" } } } ] }
/// ```
///
/// `duration` is the time the loops ran. Returns the report.
pub fn write_report_files(
    dir: &Path,
    process: &str,
    loops: &[&LoopTimer],
    duration: Duration,
) -> io::Result<ProcessLatencyReport> {
    let mut report = ProcessLatencyReport {
        process: process.to_string(),
        loops: Vec::new(),
    };
    for lt in loops {
        let mut metrics = BTreeMap::new();
        for m in lt.metrics() {
            let stem = metric_stem(process, lt.name(), &m.name);
            let hlog = format!("{stem}.hlog");
            let hgrm = format!("{stem}.hgrm");
            write_atomically(&dir.join(&hgrm), to_hgrm(&m.hist).as_bytes())?;
            let figures = MetricReport {
                p: Percentiles::of(&m.hist),
                misses: lt.misses(),
                longest_miss_run: lt.longest_miss_run(),
                skipped: lt.skipped(),
                hlog,
                hgrm,
            };
            metrics.insert(m.name.clone(), figures);
        }
        report.loops.push(LoopReport {
            loop_name: lt.name().to_string(),
            period_ns: lt.period_ns(),
            deadline_ns: lt.deadline_ns(),
            cycles: lt.cycles(),
            published: lt.published(),
            skipped: lt.skipped(),
            first_release_ns: lt.first_release_ns(),
            last_release_ns: lt.last_release_ns(),
            misses: lt.misses(),
            longest_miss_run: lt.longest_miss_run(),
            duration_ns: duration.as_nanos() as u64,
            metrics,
        });
    }
    write_json(&process_json_path(dir, process), &report)?;
    Ok(report)
}

/// Reads `<dir>/<process>.latency.json`.
pub fn read_process_report(
    dir: &Path,
    process: &str,
) -> Result<ProcessLatencyReport, crate::run_files::RunFileError> {
    read_json(&process_json_path(dir, process))
}

/// One row of the merged report.
#[derive(Debug, Clone)]
pub struct LatencyRow {
    pub process: String,
    pub loop_name: String,
    pub metric: String,
    pub p: Percentiles,
    pub above: SamplesAbove,
    /// The loop's misses (for a row [`ALL_PROCESSES`], the sum of the loops').
    pub misses: u64,
    pub longest_miss_run: u64,
}

/// The deadline accounting of one loop, as its `<process>.latency.json` has it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopDeadline {
    pub process: String,
    pub loop_name: String,
    pub deadline_ns: u64,
    /// Responses over the deadline plus skipped releases.
    pub misses: u64,
    /// Cycles that ran plus releases skipped.
    pub releases: u64,
    pub longest_miss_run: u64,
}

impl LoopDeadline {
    /// Misses in % of the releases (see [`miss_percent`]).
    pub fn miss_percent(&self) -> f64 {
        miss_percent(self.misses, self.releases)
    }
}

/// `misses` in % of `releases` (0 with no release): the one figure latency.md, the verdict and
/// a process's end line give.
pub fn miss_percent(misses: u64, releases: u64) -> f64 {
    if releases == 0 {
        0.0
    } else {
        100.0 * misses as f64 / releases as f64
    }
}

/// Every loop of a run directory's `<process>.latency.json` reports, in process name order.
pub fn read_deadlines(dir: &Path) -> io::Result<Vec<LoopDeadline>> {
    let mut out = Vec::new();
    for report in process_reports(dir)? {
        for l in report.loops {
            out.push(LoopDeadline {
                process: report.process.clone(),
                loop_name: l.loop_name,
                deadline_ns: l.deadline_ns,
                misses: l.misses,
                releases: l.cycles + l.skipped,
                longest_miss_run: l.longest_miss_run,
            });
        }
    }
    Ok(out)
}

/// The process name of merged rows.
pub const ALL_PROCESSES: &str = "all";

/// `(process, loop, metric, histogram)`.
pub type NamedHistogram = (String, String, String, Histogram<u64>);

/// Every histogram of a run directory: `(process, loop, metric, histogram)` read from the
/// `.hlog` files that the `<process>.latency.json` reports list, in process name order.
pub fn read_run_histograms(dir: &Path) -> io::Result<Vec<NamedHistogram>> {
    Ok(read_reports(dir)?
        .into_iter()
        .map(|r| (r.process, r.loop_name, r.metric, r.hist))
        .collect())
}

struct ReportEntry {
    process: String,
    loop_name: String,
    metric: String,
    hist: Histogram<u64>,
    misses: u64,
    longest_miss_run: u64,
}

/// Every `<dir>/*.latency.json`, in file name order.
fn process_reports(dir: &Path) -> io::Result<Vec<ProcessLatencyReport>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with(".latency.json"))
        })
        .collect();
    files.sort();
    files.iter().map(|f| Ok(read_json(f)?)).collect()
}

fn read_reports(dir: &Path) -> io::Result<Vec<ReportEntry>> {
    let mut out = Vec::new();
    for report in process_reports(dir)? {
        for l in report.loops {
            for (metric, m) in l.metrics {
                let hist = from_interval_log(&std::fs::read_to_string(dir.join(&m.hlog))?)?;
                out.push(ReportEntry {
                    process: report.process.clone(),
                    loop_name: l.loop_name.clone(),
                    metric,
                    hist,
                    misses: l.misses,
                    longest_miss_run: l.longest_miss_run,
                });
            }
        }
    }
    Ok(out)
}

/// Reads every `<process>.latency.json` of a run directory (and their `.hlog` files), in process
/// name order. For a metric that two or more processes have (wake-up lateness, execution,
/// response, ...) it adds a row of process [`ALL_PROCESSES`] with the exact merge (`add`) of their
/// histograms (misses summed, longest run the largest).
pub fn read_run(dir: &Path) -> io::Result<Vec<LatencyRow>> {
    let mut rows = Vec::new();
    let mut by_metric: BTreeMap<String, (Vec<Histogram<u64>>, u64, u64)> = BTreeMap::new();
    for e in read_reports(dir)? {
        rows.push(LatencyRow {
            process: e.process,
            loop_name: e.loop_name,
            metric: e.metric.clone(),
            p: Percentiles::of(&e.hist),
            above: SamplesAbove::of(&e.hist),
            misses: e.misses,
            longest_miss_run: e.longest_miss_run,
        });
        let m = by_metric.entry(e.metric).or_default();
        m.0.push(e.hist);
        m.1 += e.misses;
        m.2 = m.2.max(e.longest_miss_run);
    }
    for (metric, (hists, misses, run)) in by_metric {
        if hists.len() >= 2 {
            let h = merge(&hists);
            rows.push(LatencyRow {
                process: ALL_PROCESSES.to_string(),
                loop_name: "*".to_string(),
                metric,
                p: Percentiles::of(&h),
                above: SamplesAbove::of(&h),
                misses,
                longest_miss_run: run,
            });
        }
    }
    Ok(rows)
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

/// A percentile in µs, with `*` if it rests on few samples (see [`SamplesAbove`]).
fn us_marked(ns: u64, few: bool) -> String {
    if few { format!("{}*", us(ns)) } else { us(ns) }
}

/// `latency.md`: one line per loop on its deadline (misses / releases), then the percentiles
/// of every metric (values in µs).
pub fn latency_markdown(loops: &[LoopDeadline], rows: &[LatencyRow]) -> String {
    let mut s = String::from(
        "# Latency\n\n## Deadlines\n\n\
         A loop's releases are the cycles it was due to run: those that ran plus those skipped \
         after an overrun (for a timer loop, the due times of its release grid; for an \
         event-triggered loop, the producer's samples that woke it). A miss is a response over \
         the deadline or a skipped release; the longest run counts consecutive misses.\n\n\
         | process | loop | deadline (µs) | misses / releases | misses (%) | longest run |\n\
         |---|---|---:|---:|---:|---:|\n",
    );
    for l in loops {
        let _ = writeln!(s, "{}", miss_line(l));
    }
    s.push_str(
        "\n## Percentiles\n\n\
         Values in µs; `n` is the samples of the metric. A `*` marks a percentile with fewer \
         than 10 samples above it: it is the worst few samples, not an estimate of the tail. \
         Rows `all` merge the same metric of every process exactly.\n\n\
         | process | loop | metric | n | p50 | p90 | p99 | p99.9 | p99.99 | max |\n\
         |---|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let few = r.above.few();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.process,
            r.loop_name,
            r.metric,
            r.p.n,
            us_marked(r.p.p50_ns, few[0]),
            us_marked(r.p.p90_ns, few[1]),
            us_marked(r.p.p99_ns, few[2]),
            us_marked(r.p.p99_9_ns, few[3]),
            us_marked(r.p.p99_99_ns, few[4]),
            us(r.p.max_ns),
        );
    }
    s
}

/// The row of `l` in `latency.md`'s deadline table:
/// `| process | loop | deadline (µs) | misses / releases | misses (%) | longest run |`.
pub fn miss_line(l: &LoopDeadline) -> String {
    format!(
        "| {} | {} | {} | {} / {} | {:.3} | {} |",
        l.process,
        l.loop_name,
        us(l.deadline_ns),
        l.misses,
        l.releases,
        l.miss_percent(),
        l.longest_miss_run
    )
}

/// The `latency` block of `summary.json`: `{<process>: {<metric>: {n, p50_ns, p90_ns, p99_ns,
/// p99_9_ns, p99_99_ns, max_ns, samples_above, misses, longest_miss_run}}}`. A process with several loops has
/// its metrics keyed `<loop>.<metric>` (the stack's processes have one loop each).
pub fn latency_json(rows: &[LatencyRow]) -> LatencyBlock {
    let mut loops_of: BTreeMap<&str, std::collections::BTreeSet<&str>> = BTreeMap::new();
    for r in rows {
        loops_of.entry(&r.process).or_default().insert(&r.loop_name);
    }
    let mut out = LatencyBlock::default();
    for r in rows {
        let key = if loops_of[r.process.as_str()].len() > 1 {
            format!("{}.{}", r.loop_name, r.metric)
        } else {
            r.metric.clone()
        };
        let m = MetricSummary {
            p: r.p,
            samples_above: r.above,
            misses: r.misses,
            longest_miss_run: r.longest_miss_run,
        };
        out.0.entry(r.process.clone()).or_default().insert(key, m);
    }
    out
}

/// Merges the per-process reports of run directory `dir` into `<dir>/latency.md` and returns
/// the `latency` block for `summary.json` (see [`latency_json`]).
pub fn merge_run(dir: &Path) -> io::Result<LatencyBlock> {
    let rows = read_run(dir)?;
    let loops = read_deadlines(dir)?;
    std::fs::write(dir.join("latency.md"), latency_markdown(&loops, &rows))?;
    Ok(latency_json(&rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_histogram(seed: u64, n: u64) -> Histogram<u64> {
        let mut h = new_histogram();
        let mut x = seed;
        for _ in 0..n {
            // xorshift: a long-tailed spread from 1 µs to ~10 ms
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let v = 1_000 + (x % 1000) * (x % 1000) * (x % 10 + 1);
            uav_runtime::latency::record_clamped(&mut h, v);
        }
        h
    }

    const MS: u64 = 1_000_000;

    fn run(timer: &mut LoopTimer, cycles: u64, exec: impl Fn(u64) -> u64) {
        uav_runtime::latency::run_synthetic(timer, cycles, exec);
    }

    #[test]
    fn hgrm_parses_in_four_columns_and_agrees_with_the_v2_log() {
        let h = sample_histogram(7, 20_000);
        let log = to_interval_log(&h, "plant.physics.response", Duration::from_secs(20)).unwrap();
        assert!(log.contains("#[BaseTime:"));
        let back = from_interval_log(&log).unwrap();
        assert_eq!(back, h);
        let text = to_hgrm(&h);
        assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)\n\n"));
        // the log's histogram prints the same distribution
        assert_eq!(to_hgrm(&back), text);
        let g = parse_hgrm(&text).unwrap();
        assert!(g.rows.len() > 20);
        let last = g.rows.last().unwrap();
        assert_eq!(last.percentile, 1.0);
        assert_eq!(last.inverse, None);
        assert!(
            g.rows[..g.rows.len() - 1]
                .iter()
                .all(|r| r.inverse.is_some())
        );
        assert_eq!(last.total_count, h.len());
        assert_eq!(g.total_count, h.len());
        assert_eq!((g.buckets, g.sub_buckets), (h.buckets() as u64, 2048));
        // the unit, in a footer line: the rows stay four columns between header and footer
        assert_eq!((g.unit.as_str(), g.unit_ratio), ("us", HGRM_UNIT_RATIO));
        assert!(text.ends_with("Value unit ratio = 1000]\n"), "{text}");
        assert!((g.max - h.max() as f64 / 1000.0).abs() < 1e-3);
        assert!((g.mean - h.mean() / 1000.0).abs() < 1e-3);
        for r in &g.rows {
            // every row is the log's value at that percentile, in µs
            let v = back.value_at_quantile(r.percentile);
            assert!(
                (r.value - v as f64 / 1000.0).abs() <= back.equivalent_range(v) as f64 / 1000.0,
                "{r:?} vs {v}"
            );
            assert_eq!(
                r.total_count,
                back.count_between(0, back.highest_equivalent(v))
            );
        }
        assert!(parse_hgrm("garbage\n").is_err());
    }

    #[test]
    fn a_percentile_with_fewer_than_ten_samples_above_it_is_marked() {
        // 1..=1000 ns, each once: exact buckets, so the counts above are exact
        let mut h = new_histogram();
        for v in 1..=1000 {
            h.record(v).unwrap();
        }
        let a = SamplesAbove::of(&h);
        assert_eq!(
            (a.p50, a.p90, a.p99, a.p99_9, a.p99_99),
            (500, 100, 10, 1, 0)
        );
        assert_eq!(a.few(), [false, false, false, true, true]);
        // the position loop's case: of 752 samples about 7 lie above p99, none above p99.9
        let few = SamplesAbove::of(&sample_histogram(3, 752)).few();
        assert_eq!(few, [false, false, true, true, true]);
        assert_eq!(SamplesAbove::of(&new_histogram()).few(), [true; 5]);
        // in latency.md: a `*` on the marked percentiles only, never on max
        let row = LatencyRow {
            process: "position".into(),
            loop_name: "position".into(),
            metric: "response".into(),
            p: Percentiles::of(&h),
            above: a,
            misses: 0,
            longest_miss_run: 0,
        };
        let md = latency_markdown(&[], &[row]);
        assert!(
            md.contains(
                "| position | position | response | 1000 | 0.5 | 0.9 | 1.0 | 1.0* | 1.0* | 1.0 |"
            ),
            "{md}"
        );
    }

    #[test]
    fn the_miss_line_counts_misses_over_releases_once_per_loop() {
        let l = LoopDeadline {
            process: "plant".into(),
            loop_name: "plant".into(),
            deadline_ns: 250_000,
            misses: 172,
            releases: 60_001,
            longest_miss_run: 10,
        };
        assert_eq!(
            miss_line(&l),
            "| plant | plant | 250.0 | 172 / 60001 | 0.287 | 10 |"
        );
        let none = LoopDeadline {
            releases: 0,
            misses: 0,
            ..l
        };
        assert_eq!(none.miss_percent(), 0.0);
    }

    #[test]
    fn merging_histograms_of_several_processes_is_exact() {
        let parts: Vec<_> = (1..=3).map(|s| sample_histogram(s, 5_000 * s)).collect();
        let merged = merge(&parts);
        assert_eq!(merged.len(), parts.iter().map(|h| h.len()).sum::<u64>());
        // bucket by bucket equal to recording everything into one histogram
        let mut all = new_histogram();
        for s in 1..=3 {
            all.add(sample_histogram(s, 5_000 * s)).unwrap();
        }
        assert_eq!(merged, all);
        for v in merged.iter_recorded() {
            let c: u64 = parts
                .iter()
                .map(|h| h.count_at(v.value_iterated_to()))
                .sum();
            assert_eq!(v.count_at_value(), c);
        }
    }

    #[test]
    fn a_run_directory_merges_into_latency_md_and_the_summary_block() {
        let dir = uav_runtime::scratch_path("latency");
        let _ = std::fs::remove_dir_all(&dir);
        let mut att = LoopTimer::new("attitude", MS, None, &["imu", "setpoint"], &[]);
        run(&mut att, 500, |k| if k == 100 { 2_500_000 } else { 50_000 });
        let mut pos = LoopTimer::new("position", 20 * MS, None, &["camera"], &[]);
        run(&mut pos, 50, |_| 30_000);
        let mut plant = LoopTimer::new("plant", MS, None, &[], &["end_to_end_imu"]);
        run(&mut plant, 300, |_| 10_000);
        plant.record(0, 123_000);
        let d = Duration::from_secs(1);
        write_process_report(&dir, "attitude", &[&att], d).unwrap();
        write_process_report(&dir, "position", &[&pos], d).unwrap();
        write_process_report(&dir, "plant", &[&plant], d).unwrap();
        for f in [
            "attitude.attitude.response.hlog",
            "attitude.attitude.input_age_imu.hgrm",
            "plant.plant.end_to_end_imu.hgrm",
            "plant.latency.json",
        ] {
            assert!(dir.join(f).is_file(), "{f}");
        }
        let block = merge_run(&dir).unwrap();
        let r = block.metric("attitude", "response").unwrap();
        assert_eq!(r.p.n, 500 + att.skipped());
        assert_eq!(r.misses, att.misses());
        assert!(att.misses() >= 2);
        assert_eq!(r.longest_miss_run, att.longest_miss_run());
        assert_eq!(block.metric("plant", "end_to_end_imu").unwrap().p.n, 1);
        assert_eq!(
            block.metric("all", "wakeup_lateness").unwrap().p.n,
            att.metric("wakeup_lateness").unwrap().len() + 50 + 300
        );
        // as summary.json has it: flat keys, all numbers
        let v = serde_json::to_value(&block).unwrap();
        for k in [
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
            assert!(v["position"]["execution"][k].is_u64(), "{k}");
        }
        let md = std::fs::read_to_string(dir.join("latency.md")).unwrap();
        let row = format!(
            "| attitude | attitude | response | {} |",
            500 + att.skipped()
        );
        assert!(md.contains(&row), "{md}");
        // one miss line per loop, from the loop's own counts; no misses column on metric rows
        let line = format!(
            "| attitude | attitude | 1000.0 | {} / {} |",
            att.misses(),
            att.cycles() + att.skipped()
        );
        assert_eq!(md.matches(&line).count(), 1, "{md}");
        assert_eq!(md.matches("| attitude | attitude |").count(), 1 + 5, "{md}");
        assert!(
            !md.contains(&format!("({})", att.longest_miss_run())),
            "{md}"
        );
        // hgrm files of the run parse and agree with their logs
        let h = from_interval_log(
            &std::fs::read_to_string(dir.join("position.position.execution.hlog")).unwrap(),
        )
        .unwrap();
        let g = parse_hgrm(
            &std::fs::read_to_string(dir.join("position.position.execution.hgrm")).unwrap(),
        )
        .unwrap();
        assert_eq!(g.total_count, h.len());
        // the process report reads back typed, with the files it names
        let rep = read_process_report(&dir, "position").unwrap();
        assert_eq!(rep.process, "position");
        assert_eq!(rep.loops[0].cycles, pos.cycles());
        assert_eq!(
            rep.loops[0].metrics["execution"].hlog,
            "position.position.execution.hlog"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
