//! `dfuav-stack`: the supervisor and the user's command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use dfuav::trim::FlightMode;
use dfuav::{Vehicle, VehicleParams};

use supervisor::models::{self, Format, ModeReport};

/// Real-time flight-control stack for a ducted-fan VTOL UAV (offset-free MPC, after Manzoor et al. 2020).
#[derive(Debug, Parser)]
#[command(name = "dfuav-stack", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Trim state and input, continuous A and B, eigenvalues and controllability of a flight mode.
    Models {
        /// Flight mode: hover (0 m/s), transition (level 10 m/s), cruise (level, alpha = 5 deg).
        #[arg(long, value_parser = parse_mode, default_value = "hover")]
        mode: FlightMode,
        /// Output format.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// Also print the exact ZOH discretisation at this sample time [s].
        #[arg(long)]
        ts_s: Option<f64>,
        /// Vehicle parameters (TOML); the paper's values when absent.
        #[arg(long)]
        vehicle: Option<PathBuf>,
    },
    /// Level-flight trims from hover to cruise, continued in the duct angle of attack.
    Trims {
        /// Angle-of-attack step [deg].
        #[arg(long, default_value_t = 1.0)]
        step_deg: f64,
        /// Output format.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// Vehicle parameters (TOML); the paper's values when absent.
        #[arg(long)]
        vehicle: Option<PathBuf>,
    },
}

fn parse_mode(s: &str) -> Result<FlightMode, String> {
    s.parse()
}

fn vehicle(path: &Option<PathBuf>) -> Result<Vehicle> {
    let params = match path {
        Some(p) => VehicleParams::from_toml_file(p)?,
        None => VehicleParams::default(),
    };
    Ok(Vehicle::new(params)?)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Models { mode, format, ts_s, vehicle: path } => {
            let v = vehicle(&path)?;
            let report = ModeReport::compute(&v, mode, ts_s)?;
            match format {
                Format::Json => {
                    println!("{}", serde_json::to_string_pretty(&report.to_json(&v)).context("encoding JSON")?)
                }
                Format::Text => print!("{}", report.to_text()),
            }
        }
        Command::Trims { step_deg, format, vehicle: path } => {
            let v = vehicle(&path)?;
            print!("{}", models::trims(&v, step_deg, format)?);
            if format == Format::Json {
                println!();
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dfuav-stack: error: {e:#}");
            // Every failure here is bad input (parameters, options); exit 2 like a usage error.
            ExitCode::from(2)
        }
    }
}
