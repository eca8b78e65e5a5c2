//! `uav-link`: bridges one run's topics between this iceoryx2 domain and another, over zenoh.
//! See `uav-link --help` and the crate documentation.

use std::cell::RefCell;
use std::process::ExitCode;
use std::rc::Rc;

use clap::Parser;
use serde_json::json;
use uav_link::run::{self, Ending};
use uav_link::settings::{Args, Settings};
use uav_link::stats::{Refused, Stats, write_atomically};
use uav_link::{LinkError, monitor, zenoh_config};
use uav_runtime::shutdown::{PARENT_PID_ENV, ParentWatch, die_with_parent, install_stop_handler};

fn main() -> ExitCode {
    // First, before anything of iceoryx2 logs.
    monitor::install();
    let args = Args::parse();
    install_stop_handler();
    let settings = match Settings::from_args(args) {
        Ok(s) => s,
        Err(e) => return fail(&e),
    };
    if std::env::var_os(PARENT_PID_ENV).is_some()
        && let ParentWatch::ParentGone { expected, actual } = die_with_parent(None)
    {
        return fail(&LinkError::ParentGone { expected, actual });
    }
    let mut stats = Stats::default();
    let refused = Rc::new(RefCell::new(Refused::default()));
    let result = run::run(&settings, &mut stats, &refused);
    if let Some(path) = &settings.stats {
        let exit = match &result {
            Ok(ending) => ending.as_str().to_string(),
            Err(e) => format!("error: {e}"),
        };
        let context = json!({
            "run_id": settings.run_id,
            "domain": settings.domain,
            "namespace": zenoh_config::namespace(&settings.run_id),
            "listen": settings.listen.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
            "connect": settings.connect.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
            "exit": exit,
        });
        let record = stats.to_json(context, &refused.borrow());
        if let Err(e) = write_atomically(path, &record) {
            return fail(&LinkError::Stats {
                path: path.display().to_string(),
                detail: e.to_string(),
            });
        }
    }
    match result {
        Ok(ending) => {
            eprintln!("{}", stats.summary_line(&refused.borrow()));
            eprintln!(
                "uav-link: {} ({}), exiting",
                ending.as_str(),
                match ending {
                    Ending::RunEnded => "nobody holds the run's lock any more",
                    Ending::Signal => "SIGTERM or SIGINT",
                }
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(&e),
    }
}

fn fail(e: &LinkError) -> ExitCode {
    eprintln!("uav-link: {e}");
    ExitCode::from(1)
}
