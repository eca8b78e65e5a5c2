//! `uav-stack`: the one command users start with.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use uav_config::Config;
use uav_services::error::CommandError;
use uav_services::loops::process::Mode;
use uav_services::stack::supervisor::RunOptions;

#[derive(Parser)]
#[command(
    name = "uav-stack",
    version,
    about = "uav-rt: a hierarchical VTOL UAV controller (Bertrand, Hamel, Piet-Lahanier) as a real-time multi-process stack"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// The iceoryx2 domain to work in (1 to 8 of [A-Za-z0-9_-]; default: $UAV_RT_DOMAIN, else
    /// the default one): stacks in two domains never meet through shared memory, even with one
    /// run id (the two halves of a stack bridged by `uav-stack link`). It shortens the longest
    /// run id by about its length (with `--domain`, give `--run-id` too: the same on both halves).
    #[arg(long, value_name = "NAME", global = true)]
    domain: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// The paper's section-6 stability analysis for a configuration.
    Analyze {
        /// TOML configuration; every key has a default.
        #[arg(long, value_name = "F")]
        config: Option<PathBuf>,
        /// Print JSON (keys as in tests/reference/case1-analysis.json).
        #[arg(long)]
        json: bool,
    },
    /// A timing-aware stability certificate: eps*, the continuous and the
    /// sampled-data boundaries at the configured rates and latencies, delay
    /// margins, the stale-setpoint hold, an empirical sweep and a verdict.
    Certify(uav_services::tools::certify::CertifyArgs),
    /// The closed loop in one process, deterministic, at the configured rates.
    Sim {
        /// TOML configuration; every key has a default.
        #[arg(long, value_name = "F")]
        config: Option<PathBuf>,
        /// Simulated time in seconds (> 0).
        #[arg(long, value_name = "S", default_value_t = 20.0)]
        duration: f64,
        /// Write the trajectory as CSV (reference column names) to this file; default: none
        /// (the summary is printed either way).
        #[arg(long, value_name = "F.csv")]
        out: Option<PathBuf>,
    },
    /// Fly the stack: plant, position loop and attitude loop as three
    /// processes over iceoryx2 shared memory, with the flight recorded.
    Run {
        /// TOML configuration; every key has a default.
        #[arg(long, value_name = "F")]
        config: Option<PathBuf>,
        /// realtime: each process on its own clock; lockstep: the plant waits
        /// for the commands of its last outputs (equals `sim` to the last bit).
        #[arg(long, value_enum, default_value = "realtime")]
        mode: Mode,
        /// Simulated time in seconds (> 0).
        #[arg(long, value_name = "S", default_value_t = 15.0)]
        duration: f64,
        /// Run directory (default runs/<UTC time>-<run id>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Run id: iceoryx2 prefix and root of this stack, 1 to about 16 of [A-Za-z0-9_-] (the
        /// limit follows from the length of your iceoryx2 root, and the error says it); default:
        /// a unique one.
        #[arg(long, value_name = "ID")]
        run_id: Option<String>,
        /// Fail if the run takes longer than this (wall-clock seconds, > 0); default: 30 + 10 x
        /// the duration.
        #[arg(long, value_name = "S")]
        timeout: Option<f64>,
        /// SIGKILL process NAME (plant, position, attitude; with a hot standby also
        /// position-b, attitude-b, and <loop>-primary, <loop>-standby: the replica in that role
        /// then) TIME seconds after the start (TIME >= 0; real time only); repeatable.
        #[arg(long, value_name = "NAME@TIME")]
        kill: Vec<String>,
        /// SIGSTOP process NAME TIME seconds after the start, SIGCONT it DURATION
        /// seconds later if it is still alive (the watchdog kills one frozen for
        /// longer than its hang timeout); repeatable, e.g. attitude@5:1.
        #[arg(long, value_name = "NAME@TIME:DURATION")]
        freeze: Vec<String>,
        /// N SIGKILLs of random processes at random times between 2 s after the start and 2 s
        /// before the end, at least 0.5 s apart (real time only); default: none.
        #[arg(long, value_name = "N")]
        chaos: Option<u32>,
        /// N freezes of 1 s of random processes at random times, among the --chaos
        /// faults (each a hang for the watchdog; faults then 1.5 s apart); default: none.
        #[arg(long, value_name = "N")]
        chaos_freezes: Option<u32>,
        /// Seed of the --chaos schedule (the same seed gives the same kills).
        #[arg(long, value_name = "S", default_value_t = 1)]
        seed: u64,
        /// Start, watch and restart only these processes: `plant`, `controllers` (every
        /// process but the plant) or a list such as `position,attitude`; the others run in
        /// another domain or on another host, bridged by `uav-stack link` (give both halves
        /// the same --run-id).
        #[arg(long, value_name = "WHICH")]
        only: Option<String>,
        /// Bridge the run to zenoh while it lives (`uav-stack link` as a child of the
        /// supervisor): listen on ENDPOINT, e.g. tcp/192.168.1.10:7447; repeatable.
        #[arg(long, value_name = "ENDPOINT")]
        link_listen: Vec<String>,
        /// Like --link-listen, but connect to the other half's ENDPOINT.
        #[arg(long, value_name = "ENDPOINT")]
        link_connect: Vec<String>,
    },
    /// Bridge one run's topics between this domain and zenoh, both ways (iceoryx2's link
    /// tunnel over zenoh; scouting off: only the endpoints given are used), until the run
    /// ends or SIGTERM.
    Link {
        /// The run to bridge (the same id on both halves).
        #[arg(long, value_name = "ID")]
        run_id: String,
        /// Listen on ENDPOINT (zenoh locator, e.g. tcp/192.168.1.10:7447); repeatable.
        #[arg(long, value_name = "ENDPOINT")]
        listen: Vec<String>,
        /// Connect to ENDPOINT (the other half's --listen); repeatable.
        #[arg(long, value_name = "ENDPOINT")]
        connect: Vec<String>,
        /// Write the link's counters (per topic and direction) as JSON to this file at exit.
        #[arg(long, value_name = "F.json")]
        stats: Option<PathBuf>,
    },
    /// The live parameters of a running stack: list, get, set (the gains and eps).
    Param(uav_services::tools::param::ParamArgs),
    /// Recompute every setpoint and command of a run from the samples its loops used, and
    /// compare them with the recorded ones to the last bit. Exit status 0: every one compared
    /// is identical (what could not be verified is in the report); 5: a difference (the first
    /// one is reported); 1: not a run directory.
    Replay {
        /// The run directory (`uav-stack run --out`).
        #[arg(value_name = "RUN_DIR")]
        run_dir: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Remove what crashed runs left in /dev/shm and the iceoryx2 root.
    Clean {
        /// Only this run (default: every run with no live process).
        #[arg(long, value_name = "ID")]
        run_id: Option<String>,
    },
    /// A live view of your running stacks: per process rate, wake-up p50/p99, deadline
    /// misses, input ages, failsafe state, restarts and heartbeat, refreshed until they end.
    Top(uav_services::tools::top::TopArgs),
    /// Print the effective configuration as TOML.
    Config {
        /// TOML configuration to read; without it, the defaults.
        #[arg(long, value_name = "F")]
        config: Option<PathBuf>,
    },
}

fn run(cli: Cli) -> Result<String, CommandError> {
    if cli.domain.is_some() {
        uav_runtime::run_root::set_domain(cli.domain.as_deref())
            .map_err(|e| CommandError::Failed(format!("--domain: {e}")))?;
    }
    match cli.command {
        Command::Analyze { config, json } => {
            let config = Config::load(config.as_deref())?;
            let a = uav_services::tools::analyze::analyse(&config)?;
            Ok(if json {
                format!("{:#}\n", uav_services::tools::analyze::to_json(&a))
            } else {
                uav_services::tools::analyze::to_text(&a, config.attitude.l)
            })
        }
        Command::Certify(args) => uav_services::tools::certify::run(&args),
        Command::Sim {
            config,
            duration,
            out,
        } => {
            let config = Config::load(config.as_deref())?;
            uav_services::tools::simulate::run(&config, duration, out.as_deref())
        }
        Command::Run {
            config,
            mode,
            duration,
            out,
            run_id,
            timeout,
            kill,
            freeze,
            chaos,
            chaos_freezes,
            seed,
            only,
            link_listen,
            link_connect,
        } => {
            let faults = uav_services::stack::supervisor::faults::schedule(
                &kill,
                &freeze,
                chaos,
                chaos_freezes,
                seed,
                duration,
            )
            .map_err(|e| CommandError::Failed(e.to_string()))?;
            uav_services::stack::supervisor::run(&RunOptions {
                config,
                mode,
                duration_s: duration,
                out,
                run_id,
                timeout_s: timeout,
                kills: faults.kills,
                freezes: faults.freezes,
                only,
                link: uav_services::stack::link::Endpoints {
                    listen: link_listen,
                    connect: link_connect,
                },
            })
        }
        Command::Link {
            run_id,
            listen,
            connect,
            stats,
        } => uav_services::stack::link::exec(
            &run_id,
            &uav_services::stack::link::Endpoints { listen, connect },
            stats.as_deref(),
        ),
        Command::Param(args) => uav_services::tools::param::run(&args),
        Command::Replay { run_dir, json } => uav_services::tools::replay::run(&run_dir, json),
        Command::Clean { run_id } => uav_services::stack::supervisor::clean(run_id.as_deref()),
        Command::Top(args) => uav_services::tools::top::run(&args),
        Command::Config { config } => Ok(Config::load(config.as_deref())?.to_toml()),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            print!("{}", e.report());
            eprintln!("uav-stack: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
