//! `srpo-torture`: attacks a real `srpo-server` the way a hostile world would and reports the
//! figures `docs/RELIABILITY.md` publishes. CI runs each scenario for seconds
//! (`tests/tests/reliability.rs`); the long versions are the commands in that document.
#![forbid(unsafe_code)]

mod attack;
mod faults;
mod hostile;
mod rig;
mod soak;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use serde::Serialize;
use srpo_client::WaitMode;

/// Attack a real srpo-server: hostile wire clients, kill -9 faults, a soak under load.
///
/// Every scenario starts its own server (and clients) in a private iceoryx2 domain on a
/// temporary model directory, runs for a bounded time, stops everything it started, writes
/// `<out>/<scenario>.json` and exits non-zero if a guarantee was broken (a crash, a wrong or
/// lost answer, a torn model file served, memory or descriptors growing). The binaries it
/// starts (srpo-server, check_client, srpo-train) are built in this binary's profile if needed.
#[derive(Debug, Parser)]
#[command(name = "srpo-torture", version, long_about)]
struct Args {
    #[command(subcommand)]
    scenario: Scenario,
    /// Directory for the reports and the processes' logs.
    #[arg(long, default_value = "torture-report", global = true)]
    out: PathBuf,
    /// Server wait mode.
    #[arg(long, value_enum, default_value_t = WaitMode::Block, global = true)]
    wait: WaitMode,
    /// Also print the report as JSON on stdout.
    #[arg(long, global = true)]
    json: bool,
}

#[derive(Debug, Subcommand)]
enum Scenario {
    /// Hostile wire clients (random bytes in every field, wrong protocols and lengths, NaN,
    /// expired deadlines, floods past the quota, abandoned requests) next to two good clients.
    Wire {
        /// Seconds of attack.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Hostile client processes.
        #[arg(long, default_value_t = 2)]
        hostile: usize,
    },
    /// kill -9 of clients and of the server (restarted at once), the trainer killed while it
    /// writes versions, the model directory removed and restored; good clients retry.
    Faults {
        /// Client processes killed at random points.
        #[arg(long, default_value_t = 50)]
        client_kills: u32,
        /// Server kill -9 + restart cycles.
        #[arg(long, default_value_t = 20)]
        server_restarts: u32,
        /// Trainer runs killed while writing versions.
        #[arg(long, default_value_t = 10)]
        trainer_kills: u32,
        /// Model directory removals.
        #[arg(long, default_value_t = 2)]
        dir_removals: u32,
        /// Seed of the kill points.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Client processes at full rate while versions swap; memory and descriptors sampled.
    Soak {
        /// Client processes.
        #[arg(long, default_value_t = 4)]
        clients: usize,
        /// Seconds of load.
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
        /// Seconds between new versions.
        #[arg(long, default_value_t = 3.0)]
        swap_every: f64,
    },
    /// One hostile client process (started by `wire`).
    #[command(hide = true)]
    HostileClient {
        #[arg(long)]
        service: String,
        #[arg(long)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        domain: Option<String>,
        #[arg(long)]
        iox_root: Option<PathBuf>,
    },
}

fn emit<T: Serialize>(args: &Args, name: &str, report: &T, pass: bool) -> Result<ExitCode, String> {
    let json = serde_json::to_string_pretty(report).map_err(|e| e.to_string())?;
    let path = args.out.join(format!("{name}.json"));
    std::fs::write(&path, &json).map_err(|e| format!("{}: {e}", path.display()))?;
    if args.json {
        println!("{json}");
    }
    eprintln!(
        "{name}: {} — report {}",
        if pass { "PASS" } else { "FAIL" },
        path.display()
    );
    Ok(if pass {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn run(args: &Args) -> Result<ExitCode, String> {
    if let Scenario::HostileClient {
        service,
        seconds,
        seed,
        domain,
        iox_root,
    } = &args.scenario
    {
        let r = hostile::run(
            service,
            domain.as_deref(),
            iox_root.as_deref(),
            *seconds,
            *seed,
        )?;
        println!("{}", serde_json::to_string(&r).map_err(|e| e.to_string())?);
        return Ok(ExitCode::SUCCESS);
    }
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    match &args.scenario {
        Scenario::Wire { seconds, hostile } => {
            let rig = rig::Rig::new("wire", &args.out, args.wait.name())?;
            let r = attack::run(&rig, *seconds, *hostile)?;
            emit(args, "wire", &r, r.pass)
        }
        Scenario::Faults {
            client_kills,
            server_restarts,
            trainer_kills,
            dir_removals,
            seed,
        } => {
            let rig = rig::Rig::new("faults", &args.out, args.wait.name())?;
            let plan = faults::FaultPlan {
                client_kills: *client_kills,
                server_restarts: *server_restarts,
                trainer_kills: *trainer_kills,
                dir_removals: *dir_removals,
            };
            let r = faults::run(&rig, plan, *seed)?;
            emit(args, "faults", &r, r.pass)
        }
        Scenario::Soak {
            clients,
            seconds,
            swap_every,
        } => {
            let rig = rig::Rig::new("soak", &args.out, args.wait.name())?;
            let every = Duration::try_from_secs_f64(*swap_every)
                .map_err(|e| format!("--swap-every: {e}"))?;
            let r = soak::run(&rig, *clients, *seconds, every)?;
            emit(args, "soak", &r, r.pass)
        }
        Scenario::HostileClient { .. } => Ok(ExitCode::SUCCESS),
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("srpo-torture: {e}");
            ExitCode::from(2)
        }
    }
}
