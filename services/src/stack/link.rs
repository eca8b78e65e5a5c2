//! The zenoh link of a run: `uav-stack link` and `uav-stack run --link-listen/--link-connect`
//! start `uav-link` (its own package, so that zenoh stays out of every other binary), which
//! bridges the run's topics between this domain and zenoh.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use uav_runtime::run_root;
use uav_runtime::shutdown::PARENT_PID_ENV;

use crate::error::{CommandError, io_context};

/// The endpoints of a link: zenoh locators to listen on and to connect to.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

impl Endpoints {
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty()
    }

    fn args(&self) -> Vec<String> {
        let listen = self
            .listen
            .iter()
            .flat_map(|e| ["--listen".into(), e.clone()]);
        let connect = self
            .connect
            .iter()
            .flat_map(|e| ["--connect".into(), e.clone()]);
        listen.chain(connect).collect()
    }
}

/// `uav-link`, next to this binary (or in `$UAV_RT_BIN_DIR`).
fn binary() -> Result<PathBuf, CommandError> {
    crate::stack::supervisor::binary("link")
}

/// `uav-link` for run `run_id` in this process's domain.
fn command(
    run_id: &str,
    endpoints: &Endpoints,
    stats: Option<&Path>,
) -> Result<Command, CommandError> {
    if endpoints.is_empty() {
        return Err(CommandError::Failed(
            "a link needs at least one --listen or --connect endpoint".into(),
        ));
    }
    let mut cmd = Command::new(binary()?);
    cmd.args(["--run-id", run_id]).args(endpoints.args());
    if let Some(f) = stats {
        cmd.arg("--stats").arg(f);
    }
    match run_root::domain() {
        Some(d) => cmd.env(run_root::DOMAIN_ENV, d),
        None => cmd.env_remove(run_root::DOMAIN_ENV),
    };
    Ok(cmd)
}

/// `uav-stack link`: becomes `uav-link` (its exit status is the command's).
pub fn exec(
    run_id: &str,
    endpoints: &Endpoints,
    stats: Option<&Path>,
) -> Result<String, CommandError> {
    uav_runtime::ipc::validate_run_id(run_id).map_err(|e| CommandError::Failed(e.to_string()))?;
    let e = command(run_id, endpoints, stats)?.exec();
    Err(CommandError::Failed(format!("cannot start uav-link: {e}")))
}

/// A link the supervisor runs beside the run's processes: its log is `<dir>/link.log`, its
/// counters `<dir>/link.json`.
pub struct LinkChild {
    child: Child,
}

impl LinkChild {
    /// Starts the link of run `run_id` (`None` without endpoints).
    pub fn start(
        run_id: &str,
        endpoints: &Endpoints,
        dir: &Path,
    ) -> Result<Option<LinkChild>, CommandError> {
        if endpoints.is_empty() {
            return Ok(None);
        }
        let log_path = dir.join("link.log");
        let log = std::fs::File::create(&log_path)
            .map_err(io_context(format!("cannot create {}", log_path.display())))?;
        let child = command(run_id, endpoints, Some(&dir.join("link.json")))?
            .env(PARENT_PID_ENV, std::process::id().to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .map_err(io_context("cannot start uav-link"))?;
        Ok(Some(LinkChild { child }))
    }

    /// Whether it is still running (`Some(status text)` once it exited).
    pub fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(st)) => Some(st.to_string()),
            _ => None,
        }
    }

    /// SIGTERM, then SIGKILL after 2 s: its counters are written on the way out.
    pub fn stop(mut self) {
        if self.exited().is_some() {
            return;
        }
        // SAFETY: kill on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until {
            if self.exited().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
