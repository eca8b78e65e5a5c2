//! `uav-plant`: one process of the stack; see `uav_services::loops::plant`.

use clap::Parser;
use uav_services::loops::process::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "uav-plant",
    version,
    about = "uav-rt plant process (started by `uav-stack run`, or by hand: see the README)"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(|| uav_services::loops::plant::run(&cli.args))
}
