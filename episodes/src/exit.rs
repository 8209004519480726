//! The exit statuses of `must`, one for each way a run can end, so that a script or CI can
//! tell a mistake in what it asked for from a failure of the machine, a regression or a
//! plugin at fault.

use std::io;

/// Done.
pub const DONE: u8 = 0;
/// `regress` found a skill below its floor (or worse than `--against`'s).
pub const REGRESSION: u8 = 1;
/// The request was wrong: a flag, a value, a file or folder to read or to write to.
pub const USAGE: u8 = 2;
/// Some episodes failed through a plugin fault (a panic, a refusal, a crash, a time-out).
pub const PLUGIN_FAULT: u8 = 3;
/// An in-process plugin call hung and the run stopped with what it had finished.
pub const HANG: u8 = plugins::watchdog::HUNG_EXIT;
/// The run itself failed where the request was good: the disk full or failing, memory
/// exhausted, a training that diverged.
pub const RUNTIME: u8 = 5;

/// A failure of the run rather than of the request, for [`status_of`] to tell apart.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RuntimeFailure(pub String);

/// The exit status an error ends `must` with: [`RUNTIME`] when any cause in its chain is a
/// [`RuntimeFailure`] or an I/O error of the machine (no room, no memory, a device error;
/// as an `io::Error` or in a message that kept its text), [`USAGE`] otherwise.
pub fn status_of(err: &anyhow::Error) -> u8 {
    let runtime = err.chain().any(|cause| {
        cause.is::<RuntimeFailure>()
            || cause
                .downcast_ref::<io::Error>()
                .is_some_and(is_machine_failure)
            || cause
                .downcast_ref::<atomic_fs::IoFailure>()
                .is_some_and(|f| is_machine_failure(f.io()))
            || names_machine_failure(&cause.to_string())
    });
    if runtime { RUNTIME } else { USAGE }
}

/// The OS errors of a failing machine, as `io::Error` writes them in a message that kept only
/// its text: "... (os error 28)", or `Os { code: 28, .. }` where a library printed it with
/// `{:?}` (tch's safetensors writer does).
const MACHINE_ERRNOS: [i32; 5] = [
    libc::EIO,
    libc::ENOSPC,
    libc::EDQUOT,
    libc::EFBIG,
    libc::ENOMEM,
];

fn names_machine_failure(message: &str) -> bool {
    MACHINE_ERRNOS.iter().any(|n| {
        message.contains(&format!("(os error {n})"))
            || message.contains(&format!("Os {{ code: {n},"))
    })
}

fn is_machine_failure(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::StorageFull
            | io::ErrorKind::QuotaExceeded
            | io::ErrorKind::FileTooLarge
            | io::ErrorKind::OutOfMemory
    ) || matches!(
        e.raw_os_error(),
        Some(libc::EIO | libc::ENOSPC | libc::EDQUOT | libc::EFBIG | libc::ENOMEM)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn a_failure_of_the_machine_or_the_training_is_told_from_a_bad_request() {
        let full = Err::<(), _>(io::Error::from_raw_os_error(libc::ENOSPC))
            .context("writing models/x/backbone.safetensors")
            .unwrap_err();
        assert_eq!(status_of(&full), RUNTIME);
        // The same, where a writer kept only the io error's text.
        let text = anyhow::anyhow!(
            "writing checkpoint m: {}",
            io::Error::from_raw_os_error(libc::EFBIG)
        );
        assert_eq!(status_of(&text), RUNTIME);
        let debug = anyhow::anyhow!(
            "safetensors error m: IoError({:?})",
            io::Error::from_raw_os_error(libc::EFBIG)
        );
        assert_eq!(status_of(&debug), RUNTIME);
        let diverged: anyhow::Error = RuntimeFailure("training diverged at step 3".into()).into();
        assert_eq!(status_of(&diverged.context("training")), RUNTIME);
        // atomic-fs's own errors keep their io::Error, whatever text they are wrapped in.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        std::fs::write(&file, "").unwrap();
        let not_a_dir = atomic_fs::create_dir(&file.join("sub")).unwrap_err();
        assert!(not_a_dir.to_string().contains("creating"), "{not_a_dir}");
        assert!(not_a_dir.downcast_ref::<atomic_fs::IoFailure>().is_some());
        assert_eq!(status_of(&not_a_dir), USAGE);
        // Told by its kind, where the text names no errno.
        let full: anyhow::Error = atomic_fs::IoFailure::new(
            "writing m/loss.csv",
            io::Error::from(io::ErrorKind::StorageFull),
        )
        .into();
        assert!(!names_machine_failure(&format!("{full:#}")), "{full:#}");
        assert_eq!(status_of(&full.context("training")), RUNTIME);
        let missing = Err::<(), _>(io::Error::from(io::ErrorKind::NotFound))
            .context("tasks/nope.toml")
            .unwrap_err();
        assert_eq!(status_of(&missing), USAGE);
        assert_eq!(
            status_of(&anyhow::anyhow!("--episodes must be at least 1")),
            USAGE
        );
    }
}
