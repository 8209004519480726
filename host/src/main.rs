//! `must`: collect, train and evaluate chains of skill plugins in a rapier cell.

use std::process::ExitCode;

fn main() -> ExitCode {
    // Stop quietly when the reader goes away (`must eval ... | head`), as Unix tools do,
    // instead of panicking on the next write.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    engine::machine::keep_freed_memory();
    engine::machine::flush_denormals();
    match must::cli::run() {
        Ok(code) => code,
        Err(err) => {
            // `{:#}` puts the whole cause chain on one line.
            eprintln!("error: {err:#}");
            ExitCode::from(must::exit::status_of(&err))
        }
    }
}
