//! `uav-position`: one process of the stack; see `uav_services::loops::position`.

use clap::Parser;
use uav_services::loops::process::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "uav-position",
    version,
    about = "uav-rt position process (started by `uav-stack run`, or by hand: see the README)"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(|| uav_services::loops::position::run(&cli.args))
}
