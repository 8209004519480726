//! `must`: train, expand and evaluate chains of skill plugins in a rapier cell.

use std::process::ExitCode;

fn main() -> ExitCode {
    match must::cli::run() {
        Ok(code) => code,
        Err(err) => {
            // `{:#}` puts the whole cause chain on one line.
            eprintln!("error: {err:#}");
            ExitCode::from(2)
        }
    }
}
