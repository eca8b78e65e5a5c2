//! Shared pieces of the uav-rt benchmarks.

pub mod stackbench;

/// Writes a benchmark's `report.md` and `report.json` into `out`, and prints
/// the markdown.
pub fn write_report(out: &std::path::Path, md: &str, report: &serde_json::Value) {
    std::fs::write(out.join("report.md"), md).expect("report.md");
    let json = serde_json::to_string_pretty(report).expect("json") + "\n";
    std::fs::write(out.join("report.json"), json).expect("report.json");
    println!("{md}");
    eprintln!("wrote {}", out.display());
}

/// Value parsers whose refusal states the rule in words (clap's own ranges print
/// `0 is not in 1..=4294967295`).
pub mod args {
    use std::fmt::Display;
    use std::str::FromStr;

    /// A whole number of at least 1.
    pub fn at_least_one<T>(v: &str) -> Result<T, String>
    where
        T: FromStr + PartialOrd + From<u8>,
        T::Err: Display,
    {
        match v.parse::<T>() {
            Ok(n) if n >= T::from(1) => Ok(n),
            Ok(_) => Err("must be at least 1".into()),
            Err(e) => Err(format!("must be a whole number of at least 1 ({e})")),
        }
    }

    /// A `SCHED_FIFO` priority: 1 to 99.
    pub fn fifo_priority(v: &str) -> Result<i32, String> {
        match v.parse::<i32>() {
            Ok(p) if (1..=99).contains(&p) => Ok(p),
            _ => Err("a SCHED_FIFO priority is a whole number from 1 to 99".into()),
        }
    }

    /// A `SCHED_FIFO` priority, or 0: not set.
    pub fn fifo_priority_or_0(v: &str) -> Result<i32, String> {
        match v.parse::<i32>() {
            Ok(0) => Ok(0),
            _ => fifo_priority(v).map_err(|e| format!("{e}, or 0 (not set)")),
        }
    }
}
