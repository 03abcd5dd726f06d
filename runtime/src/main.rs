//! `lockstep`: actor, replay server and learner in one process, in a fixed
//! order (see [`runtime::lockstep`]). Prints one JSON line: the report.

use clap::Parser;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = runtime::lockstep::LockstepArgs::parse();
    match runtime::lockstep::run_from_args(&args) {
        Ok(report) => println!(
            "{}",
            serde_json::to_string(&report).expect("report serialises")
        ),
        Err(error) => {
            // One line: the error and its causes, separated by colons.
            eprintln!("lockstep: error: {:#}", anyhow::Error::from(error));
            std::process::exit(1);
        }
    }
}
