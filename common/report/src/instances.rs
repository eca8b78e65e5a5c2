//! A process's instances (one per start: the first, then one per restart), each with its own
//! files in `<run>/instances/<process>-<n>/`, merged into the run directory's files of the
//! process: `<process>.stats.json` (counts summed), the interval logs
//! `<process>.<loop>.<metric>.hlog` (every instance's intervals, in order: an exact merge),
//! their `.hgrm`, and `<process>.latency.json` (percentiles of the merged histograms; misses
//! and skipped releases summed, the longest run of misses the largest).
//!
//! An instance that was killed kept its files up to its last second (`complete` false,
//! `recorded_until_ns`); one killed before its loop began left none, and is listed with no
//! figures.

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use uav_runtime::latency::new_histogram;

use crate::latency::{Percentiles, metric_stem, process_json_path, sum_of_intervals, to_hgrm};
use crate::run_files::{
    CycleCounts, LoopReport, MetricReport, ProcessLatencyReport, ProcessStats, read_json,
    stats_path, write_atomically, write_json,
};

/// `<run>/instances/<process>-<n>`: where instance `n` of `process` keeps its files.
pub fn instance_dir(run_dir: &Path, process: &str, instance: u32) -> PathBuf {
    run_dir
        .join("instances")
        .join(format!("{process}-{instance}"))
}

/// What one instance left.
#[derive(Debug, Clone)]
pub struct InstanceFiles {
    pub instance: u32,
    /// `None`: killed before its loop began (no files).
    pub stats: Option<ProcessStats>,
    /// Its loop's report (`None` before its first second, or with no files).
    pub report: Option<LoopReport>,
    /// Samples per metric in its interval logs.
    pub samples: BTreeMap<String, u64>,
}

/// A process's instances and their merge.
#[derive(Debug, Clone)]
pub struct MergedProcess {
    /// The sum over the instances (identity of the last one that left figures).
    pub stats: ProcessStats,
    /// The merged loop report, if any instance left one.
    pub report: Option<LoopReport>,
    pub instances: Vec<InstanceFiles>,
}

/// The interval logs of an instance directory, by metric: `<process>.<loop>.<metric>.hlog`.
fn interval_logs(dir: &Path, process: &str) -> io::Result<BTreeMap<(String, String), PathBuf>> {
    let mut out = BTreeMap::new();
    let prefix = format!("{process}.");
    for e in std::fs::read_dir(dir)?.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let Some(stem) = name
            .strip_prefix(&prefix)
            .and_then(|n| n.strip_suffix(".hlog"))
        else {
            continue;
        };
        if let Some((loop_name, metric)) = stem.split_once('.') {
            out.insert((loop_name.to_string(), metric.to_string()), e.path());
        }
    }
    Ok(out)
}

/// A run file an instance may not have written yet (killed before): `None` if it is not there,
/// an error if it is there and unreadable.
fn read_if_written<T: serde::de::DeserializeOwned>(path: &Path) -> io::Result<Option<T>> {
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(read_json(path)?))
}

/// The sum of several instances' counts; the first and last cycle the earliest and latest.
fn sum_counts(all: &[CycleCounts]) -> CycleCounts {
    let mut c = CycleCounts::default();
    for x in all.iter().filter(|x| x.cycles > 0) {
        if c.cycles == 0 {
            c.first_cycle_ns = x.first_cycle_ns;
        }
        c.first_cycle_ns = c.first_cycle_ns.min(x.first_cycle_ns);
        c.last_cycle_ns = c.last_cycle_ns.max(x.last_cycle_ns);
        c.cycles += x.cycles;
    }
    for x in all {
        c.skipped_releases += x.skipped_releases;
        c.published += x.published;
        c.events_failed += x.events_failed;
    }
    c
}

/// Merges instances `0..count` of `process` (their directories under `run_dir`) into
/// `run_dir`'s files of the process (see the module documentation) and returns what each left.
/// The merged rate is the cycles over the time the instances ran, not counting the downtime
/// between them.
pub fn merge_process(run_dir: &Path, process: &str, count: u32) -> io::Result<MergedProcess> {
    let mut instances = Vec::new();
    // (loop, metric) -> (histogram, interval lines of every instance, header of the first)
    let mut logs: BTreeMap<(String, String), (Histogram<u64>, String, String)> = BTreeMap::new();
    for n in 0..count {
        let dir = instance_dir(run_dir, process, n);
        let stats: Option<ProcessStats> = read_if_written(&stats_path(&dir, process))?;
        let report = read_if_written::<ProcessLatencyReport>(&process_json_path(&dir, process))?
            .and_then(|r| r.loops.into_iter().next());
        let mut samples = BTreeMap::new();
        if dir.exists() {
            for (key, path) in interval_logs(&dir, process)? {
                let text = std::fs::read_to_string(&path)?;
                let h = sum_of_intervals(&text)
                    .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
                samples.insert(key.1.clone(), h.len());
                let entry = logs.entry(key).or_insert_with(|| {
                    let header: String = text
                        .lines()
                        .filter(|l| l.starts_with('#'))
                        .map(|l| format!("{l}\n"))
                        .collect();
                    (new_histogram(), String::new(), header)
                });
                entry
                    .0
                    .add(&h)
                    .map_err(|e| io::Error::other(format!("{e:?}")))?;
                let pid = stats.as_ref().map_or(0, |s| s.pid);
                entry.1.push_str(&format!("#instance {n} (pid {pid})\n"));
                for l in text
                    .lines()
                    .filter(|l| !l.starts_with('#') && !l.is_empty())
                {
                    entry.1.push_str(l);
                    entry.1.push('\n');
                }
            }
        }
        instances.push(InstanceFiles {
            instance: n,
            stats,
            report,
            samples,
        });
    }
    let with_stats: Vec<&ProcessStats> =
        instances.iter().filter_map(|i| i.stats.as_ref()).collect();
    let Some(last) = with_stats.last() else {
        return Err(io::Error::other(format!(
            "{process}: none of its {count} instance(s) left any statistics"
        )));
    };
    let mut stats = (*last).clone();
    stats.counts = sum_counts(&with_stats.iter().map(|s| s.counts).collect::<Vec<_>>());
    stats.rejected = BTreeMap::new();
    for s in &with_stats {
        for (input, n) in &s.rejected {
            *stats.rejected.entry(input.clone()).or_default() += n;
        }
    }
    // Cycles over the time the instances ran (each its own first to last cycle).
    let (runs, span): (u64, u64) = with_stats
        .iter()
        .filter(|s| s.counts.cycles > 1)
        .map(|s| {
            (
                s.counts.cycles - 1,
                s.counts.last_cycle_ns - s.counts.first_cycle_ns,
            )
        })
        .fold((0, 0), |(a, b), (c, d)| (a + c, b + d));
    stats.rate_hz = if span > 0 {
        runs as f64 * 1e9 / span as f64
    } else {
        0.0
    };
    stats.write(run_dir).map_err(io::Error::from)?;
    let report = merge_reports(run_dir, process, &instances, &logs)?;
    Ok(MergedProcess {
        stats,
        report,
        instances,
    })
}

/// Writes the merged interval logs, `.hgrm` files and `<process>.latency.json`.
fn merge_reports(
    run_dir: &Path,
    process: &str,
    instances: &[InstanceFiles],
    logs: &BTreeMap<(String, String), (Histogram<u64>, String, String)>,
) -> io::Result<Option<LoopReport>> {
    let reports: Vec<&LoopReport> = instances.iter().filter_map(|i| i.report.as_ref()).collect();
    let Some(first) = reports.first() else {
        return Ok(None);
    };
    let sum = |f: fn(&LoopReport) -> u64| reports.iter().map(|r| f(r)).sum::<u64>();
    let mut merged = LoopReport {
        loop_name: first.loop_name.clone(),
        period_ns: first.period_ns,
        deadline_ns: first.deadline_ns,
        cycles: sum(|r| r.cycles),
        published: sum(|r| r.published),
        skipped: sum(|r| r.skipped),
        first_release_ns: first.first_release_ns,
        last_release_ns: reports.last().map_or(0, |r| r.last_release_ns),
        misses: sum(|r| r.misses),
        longest_miss_run: reports
            .iter()
            .map(|r| r.longest_miss_run)
            .max()
            .unwrap_or(0),
        duration_ns: sum(|r| r.duration_ns),
        metrics: BTreeMap::new(),
    };
    for ((loop_name, metric), (hist, lines, header)) in logs {
        if *loop_name != merged.loop_name {
            continue;
        }
        let stem = metric_stem(process, loop_name, metric);
        let (hlog, hgrm) = (format!("{stem}.hlog"), format!("{stem}.hgrm"));
        write_atomically(&run_dir.join(&hlog), format!("{header}{lines}").as_bytes())?;
        write_atomically(&run_dir.join(&hgrm), to_hgrm(hist).as_bytes())?;
        merged.metrics.insert(
            metric.clone(),
            MetricReport {
                p: Percentiles::of(hist),
                misses: merged.misses,
                longest_miss_run: merged.longest_miss_run,
                skipped: merged.skipped,
                hlog,
                hgrm,
            },
        );
    }
    let report = ProcessLatencyReport {
        process: process.to_string(),
        loops: vec![merged.clone()],
    };
    write_json(&process_json_path(run_dir, process), &report)?;
    Ok(Some(merged))
}
