//! What a run shows and leaves: its progress bar, its summary on the terminal, its report
//! files, and the exit status of episodes lost to plugin faults.

use std::process::ExitCode;

use indicatif::{ProgressBar, ProgressStyle};

use super::{Comparison, Report};
use crate::fsutil::write_atomic;

pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// A report's policy, its table and its task completion, for the terminal.
pub fn print_summary(report: &Report) {
    println!("{}", report.policy);
    print!("{}", report.table());
    println!(
        "task completion {} over {} episodes (Wilson 95% interval)",
        super::stats::rate_words(report.task_completion, report.task_interval()),
        report.episodes
    );
    if !report.sequences.is_empty() {
        print!("{}", super::sequences::markdown(&report.sequences));
    }
}

/// Exit status of a run in which some episodes failed through a plugin fault.
pub const PLUGIN_FAULT_EXIT: u8 = crate::exit::PLUGIN_FAULT;

/// 0, or [`PLUGIN_FAULT_EXIT`] with a line saying so when `faults` episodes failed that way.
pub fn fault_status(faults: usize) -> ExitCode {
    if faults == 0 {
        return ExitCode::SUCCESS;
    }
    eprintln!(
        "error: {faults} episode(s) failed through a plugin fault (see the report's failures); \
         exit status {PLUGIN_FAULT_EXIT}"
    );
    ExitCode::from(PLUGIN_FAULT_EXIT)
}

/// Print a report's tables and write its files into `out`.
pub fn write_report(report: &Report, out: &std::path::Path) -> anyhow::Result<()> {
    print_summary(report);
    for (b, c) in report.baselines.iter().zip(&report.comparisons) {
        println!();
        print_summary(b);
        match (
            c.mean_execution_steps,
            c.baseline_mean_execution_steps,
            c.speedup,
        ) {
            (Some(a), Some(bm), Some(s)) => println!(
                "on the {} episodes both completed: {a:.0} vs {bm:.0} execution steps ({})",
                c.both_completed,
                Comparison::speed_words(s)
            ),
            _ => println!("no episode was completed by both"),
        }
        println!(
            "task completion against {}: p = {:.3} (two-sided Fisher exact test)",
            c.baseline, c.task_completion_p
        );
    }
    let json = serde_json::to_string_pretty(report)?;
    write_atomic(&out.join("report.json"), json.as_bytes())?;
    write_atomic(&out.join("report.md"), report.markdown().as_bytes())?;
    write_atomic(&out.join("report.html"), super::html(report).as_bytes())?;
    // Where each skill took over in the first policy's episodes, for `regress --starts`.
    let mut handovers = String::new();
    for h in report.episode_results.iter().flat_map(|e| &e.handovers) {
        handovers.push_str(&serde_json::to_string(h)?);
        handovers.push('\n');
    }
    write_atomic(
        &out.join(crate::episode::handover::HANDOVERS_FILE),
        handovers.as_bytes(),
    )?;
    println!("wrote {}", out.join("report.json").display());
    Ok(())
}
