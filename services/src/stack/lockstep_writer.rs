//! Writing what a lockstep recorder held in memory: the CSV files shared between worker
//! threads (each file whole on one of them) and the MCAP log on a thread of its own, all at
//! once ([`write_held`]); and, once the memory bound is reached mid-flight, the writer thread
//! that writes what was held and then each drain after it ([`SpillThread`]), so that the
//! recorder's drains never wait for text to be formatted.

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::thread::{Builder, JoinHandle};

use crate::stack::csv_files::{CsvFiles, CsvJob, RowFormat};
use crate::stack::held_samples::{Batch, HeldSamples};
use crate::stack::mcap_log::{CHUNK_INTERVAL, McapLog};
use crate::stack::recorder::{RecorderError, thread_cpu_us};

/// CPU time of the threads that wrote the files (user and system), µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriteCpu {
    /// The CSV writers' (summed over them).
    pub csv_us: u64,
    /// The MCAP log's.
    pub mcap_us: u64,
}

impl std::ops::AddAssign for WriteCpu {
    fn add_assign(&mut self, other: WriteCpu) {
        self.csv_us += other.csv_us;
        self.mcap_us += other.mcap_us;
    }
}

/// Shares the jobs between `workers` threads, the costliest first, each to the least loaded
/// (longest processing time first: within 4/3 of the best split).
fn share(mut jobs: Vec<CsvJob<'_>>, workers: usize) -> Vec<Vec<CsvJob<'_>>> {
    jobs.sort_by_key(|j| std::cmp::Reverse(j.weight));
    let mut groups: Vec<(usize, Vec<CsvJob>)> = (0..workers.max(1)).map(|_| (0, vec![])).collect();
    for job in jobs {
        let least = groups
            .iter_mut()
            .min_by_key(|(load, _)| *load)
            .expect("a worker");
        least.0 += job.weight;
        least.1.push(job);
    }
    groups
        .into_iter()
        .map(|(_, g)| g)
        .filter(|g| !g.is_empty())
        .collect()
}

/// Writes every held sample: the CSVs over one worker per core, the MCAP log (if any) on a
/// thread of its own beside them. Every CSV file is flushed, and the MCAP log's last chunk
/// closed and on disk, when it returns; the MCAP log is not finished (no summary yet).
pub fn write_held(
    held: &HeldSamples,
    csv: &mut CsvFiles,
    mcap: Option<&mut McapLog>,
    format: &RowFormat,
) -> Result<WriteCpu, RecorderError> {
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
    let groups = share(csv.jobs(held, format), workers);
    let spawn_error = |e: std::io::Error| RecorderError::Thread(e.to_string());
    std::thread::scope(|s| {
        let mcap = match mcap {
            Some(log) => Some(
                Builder::new()
                    .name("mcap".into())
                    .spawn_scoped(s, move || {
                        log.held(held);
                        log.flush().map(|()| thread_cpu_us())
                    })
                    .map_err(spawn_error)?,
            ),
            None => None,
        };
        let mut writers = Vec::new();
        for (i, group) in groups.into_iter().enumerate() {
            let writer = Builder::new()
                .name(format!("csv-{i}"))
                .spawn_scoped(s, move || {
                    let mut line = String::with_capacity(1024);
                    for job in group {
                        (job.write)(&mut line)?;
                    }
                    Ok::<_, RecorderError>(thread_cpu_us())
                })
                .map_err(spawn_error)?;
            writers.push(writer);
        }
        let mut cpu = WriteCpu::default();
        for w in writers {
            cpu.csv_us += w.join().map_err(|_| RecorderError::Panicked)??;
        }
        if let Some(m) = mcap {
            cpu.mcap_us = m.join().map_err(|_| RecorderError::Panicked)??;
        }
        Ok(cpu)
    })
}

/// What the writer thread wrote: the MCAP log's messages per channel (if any) and the CPU of
/// the threads that wrote.
pub struct Spilled {
    pub mcap_messages: Option<BTreeMap<String, u64>>,
    pub cpu: WriteCpu,
}

/// The writer of a lockstep flight whose held samples reached the memory bound: it writes
/// what was held, then every drain handed over after it, in order, each file flushed and the
/// MCAP log's chunk closed every [`CHUNK_INTERVAL`] as a streaming recorder's are (so a
/// killed supervisor leaves a prefix). It is never told to drop anything: the recorder's
/// drains stay cheap, and the flight, slowed by the writing, sends what the writer can take.
pub struct SpillThread {
    tx: Option<mpsc::Sender<Batch>>,
    thread: JoinHandle<Result<Spilled, RecorderError>>,
}

impl SpillThread {
    /// Starts the writer thread with what was held.
    pub fn start(
        held: HeldSamples,
        mut csv: CsvFiles,
        mut mcap: Option<McapLog>,
        format: RowFormat,
    ) -> Result<SpillThread, RecorderError> {
        let (tx, rx) = mpsc::channel::<Batch>();
        let thread = Builder::new()
            .name("flight-log".into())
            .spawn(move || {
                let mut cpu = write_held(&held, &mut csv, mcap.as_mut(), &format)?;
                drop(held);
                let mut line = String::with_capacity(1024);
                // Its own CPU on the MCAP log, to tell from the rest (the CSVs).
                let mut own_mcap_us = 0;
                loop {
                    match rx.recv_timeout(CHUNK_INTERVAL / 2) {
                        Ok(mut batch) => {
                            // What queued meanwhile goes in one write.
                            while let Ok(mut later) = rx.try_recv() {
                                batch.append(&mut later);
                            }
                            csv.write_batch(&batch, &format, &mut line)?;
                            if let Some(log) = &mut mcap {
                                let before = thread_cpu_us();
                                log.batch(&batch);
                                own_mcap_us += thread_cpu_us() - before;
                            }
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => {}
                        Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    }
                    if let Some(log) = &mut mcap {
                        log.tick()?;
                    }
                }
                let before = thread_cpu_us();
                let mcap_messages = mcap.map(McapLog::finish).transpose()?;
                own_mcap_us += thread_cpu_us() - before;
                cpu += WriteCpu {
                    csv_us: thread_cpu_us() - own_mcap_us,
                    mcap_us: own_mcap_us,
                };
                Ok(Spilled { mcap_messages, cpu })
            })
            .map_err(|e| RecorderError::Thread(e.to_string()))?;
        Ok(SpillThread {
            tx: Some(tx),
            thread,
        })
    }

    /// Hands a drain's samples over (never blocks).
    pub fn send(&self, batch: Batch) {
        if batch.is_empty() {
            return;
        }
        // A writer that stopped has its error, which `finish` returns.
        if let Some(tx) = &self.tx {
            let _ = tx.send(batch);
        }
    }

    /// Writes what was handed over, closes the files and returns what it wrote.
    pub fn finish(mut self) -> Result<Spilled, RecorderError> {
        drop(self.tx.take());
        self.thread.join().map_err(|_| RecorderError::Panicked)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(weight: usize) -> CsvJob<'static> {
        CsvJob {
            weight,
            write: Box::new(|_| Ok(())),
        }
    }

    #[test]
    fn the_files_are_shared_the_costliest_first_to_the_least_loaded_worker() {
        let groups = share(vec![job(160), job(280), job(100), job(18), job(5)], 2);
        let loads: Vec<usize> = groups
            .iter()
            .map(|g| g.iter().map(|j| j.weight).sum())
            .collect();
        assert_eq!(loads, [280, 283]);
        // more workers than files: one file each, no idle thread started
        assert_eq!(share(vec![job(1), job(2)], 4).len(), 2);
        assert_eq!(share(vec![job(1), job(2)], 0).len(), 1);
    }
}
