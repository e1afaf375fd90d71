//! `srpo-model`: inspect, run and import SRPO model files.

#![forbid(unsafe_code)]

mod commands;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use srpo_policy::KernelChoice;

/// Inspect, run and import SRPO model files (safetensors + srpo metadata).
///
/// A model file holds one versioned SRPO policy (and optionally its diffusion behaviour model
/// and IQL critic). Every command validates the whole file first and names the file and the
/// field on any problem. Exit status: 0 on success, 1 on any error, 2 on bad usage.
#[derive(Debug, Parser)]
#[command(name = "srpo-model", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate a model file and print its metadata, dims, versions and checksums.
    Inspect {
        /// The model file.
        file: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Run one forward pass of the policy on an observation.
    Act {
        /// The model file.
        file: PathBuf,
        /// The observation, comma-separated (e.g. `--obs=-0.1,0.2,...`), as many values as
        /// the model's `obs_dim`.
        #[arg(long, allow_hyphen_values = true, value_name = "V,V,...")]
        obs: String,
        /// Print `{"action": [...], "model_version": N}`.
        #[arg(long)]
        json: bool,
        /// Forward kernel: auto picks the fastest this CPU supports.
        #[arg(long, value_enum, default_value_t = KernelChoice::Auto)]
        kernel: KernelChoice,
    },
    /// Turn a PyTorch state_dict (.safetensors without srpo metadata, or .pth from
    /// `torch.save`) into a versioned model file in DIR, written atomically.
    ///
    /// Tensor names follow SRPO's `Dirac_Policy` (`net.0.weight`, ... `[out, in]`); the
    /// `SRPO_policy.` prefix of `SRPO.state_dict()` is accepted, and `diffusion_behavior.*` and
    /// critic (`q0.*`, `q0_target.*`, `vf.*`) tensors are kept as the optional components.
    /// Dims come from the shapes.
    Import(commands::ImportArgs),
    /// List the forward kernels and which this CPU supports.
    Kernels,
    /// End-to-end demo on the bundled hopper policy (made with the official PyTorch modules):
    /// import the `.pth` into a versioned model file, validate it, act, and time the forward.
    Demo {
        /// Forward passes to time.
        #[arg(long, default_value_t = 20_000)]
        iterations: usize,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { file, json } => commands::inspect(&file, json),
        Command::Act {
            file,
            obs,
            json,
            kernel,
        } => commands::act(&file, &obs, json, kernel),
        Command::Import(args) => commands::import(&args),
        Command::Kernels => commands::kernels(),
        Command::Demo { iterations } => commands::demo(iterations),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
