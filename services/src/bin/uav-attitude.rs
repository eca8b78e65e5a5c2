//! `uav-attitude`: one process of the stack; see `uav_services::loops::attitude`.

use clap::Parser;
use uav_services::loops::process::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "uav-attitude",
    version,
    about = "uav-rt attitude process (started by `uav-stack run`, or by hand: see the README)"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(|| uav_services::loops::attitude::run(&cli.args))
}
