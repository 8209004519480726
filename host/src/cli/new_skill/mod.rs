//! `must new-skill`: write a skill plugin crate that builds on its own, outside this
//! workspace, against `skill-api` alone, with a task file and the next commands.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::fsutil::{create_dir, write_atomic};

/// The skill's source, with `__NAME__` and `__LIB__` to fill in.
const LIB_RS: &str = include_str!("template_lib.rs");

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
    let cargo = format!(
        r#"[package]
name = "must-skill-{name}"
version = "0.1.0"
edition = "2024"
description = "The {name} skill for must"

[lib]
crate-type = ["cdylib"]

[dependencies]
skill-api = {{ path = "{api}" }}

[profile.release]
debug = "line-tables-only"

# A crate of its own, not a member of any workspace above it.
[workspace]
"#,
        api = skill_api.display()
    );
    let task = format!(
        r#"# {name} alone, from its own scene sampler.
name = "{name}-alone"
sequence = ["{name}"]
goals = ["top-left", "top-right", "bottom-left", "bottom-right"]
objects = ["long-box"]
step_limit = 600
hold_steps = 20
"#
    );
    let readme = format!(
        r#"# The `{name}` skill

A skill plugin for `must`, written by `must new-skill {name}`. `src/lib.rs` holds its scene
sampler, its scripted expert and its success test; `task.toml` runs it alone.

From the `must` repository, with this crate at `DIR`:

```
cargo build --release --manifest-path DIR/Cargo.toml
must skills --plugins DIR/target/release
must eval --task DIR/task.toml --policy expert --plugins DIR/target/release --out out/{name}-expert
must expand --model models/default --skill {name} --task DIR/task.toml \
    --plugins DIR/target/release --out models/with-{name}
must regress --model models/with-{name} --skill {name} --plugins DIR/target/release
```

`must skills` lists `{name}` as untrained against `--model models/default` and as expanded
against the new model; `must regress` checks it against the floor in its descriptor.

## Its regression suite in this crate's own CI

Commit the expanded model (`models/with-{name}`) here. CI then needs no libtorch: the light
build of `must` (plain Rust, the shipped plugins beside it) runs the suite, with this crate
built first (`cargo build --release`):

```
git clone --depth 1 MUST_REPOSITORY must && bash must/scripts/light-build.sh
must/target/light/must regress --model models/with-{name} --skill {name} --plugins target/release
```
"#
    );
    vec![
        (PathBuf::from("Cargo.toml"), cargo),
        (
            PathBuf::from("src/lib.rs"),
            LIB_RS.replace("__NAME__", name).replace("__LIB__", &lib),
        ),
        (PathBuf::from("task.toml"), task),
        (PathBuf::from("README.md"), readme),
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
