//! `actor`: one actor process. Parses the command line and hands it to the
//! library (all logic is in `actor::run`, testable without a process).

use clap::Parser;

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = actor::Cli::parse();
    if let Err(error) = actor::run(cli) {
        // One line: the error and its causes, separated by colons.
        eprintln!("actor: error: {:#}", anyhow::Error::from(error));
        std::process::exit(1);
    }
}
