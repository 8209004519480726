//! `must new-skill`: write a skill plugin crate that builds on its own, outside this
//! workspace, against `skill-api` alone, with a task file and the next commands.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::fsutil::{create_dir, write_atomic};

// The crate's files, with `__NAME__` (the skill), `__LIB__` (its library) and `__API__`
// (the skill-api folder) to fill in.
const CARGO_TOML: &str = include_str!("cargo.toml.in");
const LIB_RS: &str = include_str!("lib.rs.in");
const TASK_TOML: &str = include_str!("task.toml.in");
const README_MD: &str = include_str!("README.md.in");

/// Where this build of `must` found `skill-api` (the crate a new skill depends on).
const SKILL_API: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../skill-api");

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The skill's name: lowercase letters, digits and `-`, starting with a letter.
    pub name: String,
    /// Folder to create the crate in (must not exist, or be empty).
    #[arg(long, value_name = "DIR")]
    pub dir: PathBuf,
    /// The `skill-api` crate to depend on (default: the one this `must` was built with).
    #[arg(long, value_name = "DIR")]
    pub skill_api: Option<PathBuf>,
}

fn check_name(name: &str) -> anyhow::Result<()> {
    let ok = name.starts_with(|c: char| c.is_ascii_lowercase())
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
        && !name.ends_with('-');
    if !ok {
        anyhow::bail!(
            "skill name `{name}`: use lowercase letters, digits and `-`, starting with a letter"
        );
    }
    Ok(())
}

/// The files of a new skill crate, by path relative to its folder.
pub fn files(name: &str, skill_api: &Path) -> Vec<(PathBuf, String)> {
    let lib = format!("must_skill_{}", name.replace('-', "_"));
    let api = skill_api.display().to_string();
    let fill = |template: &str| {
        template
            .replace("__NAME__", name)
            .replace("__LIB__", &lib)
            .replace("__API__", &api)
    };
    vec![
        (PathBuf::from("Cargo.toml"), fill(CARGO_TOML)),
        (PathBuf::from("src/lib.rs"), fill(LIB_RS)),
        (PathBuf::from("task.toml"), fill(TASK_TOML)),
        (PathBuf::from("README.md"), fill(README_MD)),
    ]
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    check_name(&args.name)?;
    if args
        .dir
        .read_dir()
        .map(|mut d| d.next().is_some())
        .unwrap_or(false)
    {
        anyhow::bail!(
            "{} exists and is not empty; choose another --dir",
            args.dir.display()
        );
    }
    let api = args
        .skill_api
        .clone()
        .unwrap_or_else(|| PathBuf::from(SKILL_API));
    let api = api.canonicalize().map_err(|e| {
        anyhow::anyhow!(
            "--skill-api {}: {e} (point it at the skill-api folder of the must repository)",
            api.display()
        )
    })?;
    // Written into a sibling and renamed: the crate appears whole or not at all.
    // An empty --dir (checked above) is replaced.
    crate::fsutil::publish_dir(&args.dir, true, |tmp| {
        for (path, text) in files(&args.name, &api) {
            let path = tmp.join(path);
            create_dir(path.parent().expect("a file in a folder"))?;
            write_atomic(&path, text.as_bytes())?;
        }
        Ok(())
    })?;
    let dir = args.dir.display();
    println!("wrote the `{}` skill crate in {dir}:", args.name);
    println!("  cargo build --release --manifest-path {dir}/Cargo.toml");
    println!("  must skills --plugins {dir}/target/release");
    println!("(the next commands are in {dir}/README.md)");
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked() {
        assert!(check_name("lift").is_ok());
        assert!(check_name("lift-2").is_ok());
        for bad in ["", "Lift", "2lift", "lift-", "li ft", "lift_x"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_template_is_filled_in() {
        let files = files("lift-2", Path::new("/x/skill-api"));
        let lib = &files[1].1;
        assert!(lib.contains(r#"name: "lift-2""#) && !lib.contains("__NAME__"));
        assert!(lib.contains("libmust_skill_lift_2.so"));
        assert!(
            files[0]
                .1
                .contains(r#"skill-api = { path = "/x/skill-api" }"#)
        );
    }
}
