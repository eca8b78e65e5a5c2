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
