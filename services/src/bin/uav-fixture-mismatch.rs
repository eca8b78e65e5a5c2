//! Test fixture for `tests/stack.rs::a_process_with_another_layout_or_qos_is_refused_clearly`:
//! a process built from a configuration that disagrees with the running
//! stack. It opens the run's `imu` service either with another message
//! layout under the same type name (`--variant layout`) or with another QoS
//! (`--variant qos`), prints the error and exits with status 1.

use clap::{Parser, ValueEnum};
use uav_msgs::{CONTROL_QOS, Header, Qos, Topic, ZeroCopySend};
use uav_runtime::ipc::{Ipc, Wakeup};

/// Test fixture: opens a running stack's `imu` service as a process that disagrees with it, and
/// exits with status 1 and the error if it is refused (0 if it is not).
#[derive(Parser)]
#[command(name = "uav-fixture-mismatch")]
struct Cli {
    /// Run id of the running stack.
    #[arg(long, value_name = "ID")]
    run_id: String,
    /// What disagrees.
    #[arg(long, value_enum)]
    variant: Variant,
}

/// The ways the fixture disagrees with the stack.
#[derive(Clone, Copy, ValueEnum)]
enum Variant {
    /// Subscribes with another `Imu` layout under the same type name.
    Layout,
    /// Publishes with another QoS (history size 8).
    Qos,
}

/// `Imu` as another build might have it: one field more.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Imu")]
struct ImuWithTemperature {
    header: Header,
    r: [f64; 9],
    omega_rad_s: [f64; 3],
    temperature_c: f64,
}

impl uav_msgs::Message for ImuWithTemperature {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}

struct OtherLayout;
impl Topic for OtherLayout {
    type Msg = ImuWithTemperature;
    const NAME: &'static str = "imu";
    const QOS: Qos = CONTROL_QOS;
}

struct OtherQos;
impl Topic for OtherQos {
    type Msg = uav_msgs::Imu;
    const NAME: &'static str = "imu";
    const QOS: Qos = Qos {
        history_size: 8,
        ..CONTROL_QOS
    };
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let ipc = match Ipc::new(&cli.run_id, "mismatch") {
        Ok(ipc) => ipc,
        Err(e) => {
            eprintln!("uav-fixture-mismatch: {e}");
            return std::process::ExitCode::from(1);
        }
    };
    let result = match cli.variant {
        Variant::Layout => ipc.subscriber::<OtherLayout>().map(|_| ()),
        Variant::Qos => ipc.publisher::<OtherQos>(Wakeup::Silent).map(|_| ()),
    };
    match result {
        Ok(()) => {
            println!("opened the imu service: no disagreement detected");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("uav-fixture-mismatch: {e}");
            std::process::ExitCode::from(1)
        }
    }
}
