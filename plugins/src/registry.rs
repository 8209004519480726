//! Discovery and loading of skill plugins.
//!
//! Plugins are native code, so only the folders the user names (plus the build's default
//! plugin folder) are searched, never the current directory. Each file is loaded by path:
//! read the API version symbol, check it, check the root module's layout, construct the
//! skill and validate its descriptor. Failures are gathered per file, never fatal to the
//! host. Libraries are never unloaded (abi_stable's design): discover, check, keep.

use std::path::{Path, PathBuf};

use abi_stable::library::{RawLibrary, lib_header_from_raw_library};
use skill_api::{API_VERSION, API_VERSION_SYMBOL, ApiVersion, SkillDescriptor, SkillModRef, v1_0};

use super::isolate::{self, ChildPool, Hello, Isolation, Limits};
use super::skill::{Backend, Module, Plugin, SkillHandle};

/// Where discovered plugins run, and under which limits when out of process.
#[derive(Clone, Copy, Debug)]
pub struct Placement {
    pub isolation: Isolation,
    pub limits: Limits,
}

impl Placement {
    /// Every plugin in the host's process, calls unwatched.
    pub const IN_PROCESS: Placement = Placement {
        isolation: Isolation::None,
        limits: Limits {
            timeout: std::time::Duration::from_secs(3600),
            memory: 0,
        },
    };
}

/// Prefix of the built-in plugins' file names in the default folder, which also holds
/// every other library the build made.
const BUILTIN_PREFIX: &str = "libmust_skill_";

/// Why one plugin file could not be used.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadError {
    pub path: PathBuf,
    pub reason: String,
    /// The file is a usable plugin, but of a skill an earlier file already provides: which
    /// one a command would run is then in doubt.
    pub duplicate: bool,
}

impl std::fmt::Display for LoadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.reason)
    }
}

/// What discovery found: the usable plugins, in file-name order per folder, and the files
/// that failed.
#[derive(Default)]
pub struct Registry {
    pub plugins: Vec<Plugin>,
    pub errors: Vec<LoadError>,
}

/// The build's default plugin folder: next to the running `must` binary.
pub fn default_plugin_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?;
    // Test binaries live one level down, in `deps/`.
    if dir.file_name().is_some_and(|n| n == "deps") {
        dir.parent().map(Path::to_path_buf)
    } else {
        Some(dir.to_path_buf())
    }
}

fn is_shared_library(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e == std::env::consts::DLL_EXTENSION)
}

/// List candidate files of one folder, sorted so that discovery order is stable.
fn candidates(dir: &Path, builtin_only: bool) -> anyhow::Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("plugin folder {}: {e}", dir.display()))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_shared_library(p))
        .filter(|p| {
            !builtin_only
                || p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(BUILTIN_PREFIX))
        })
        .collect();
    files.sort();
    Ok(files)
}

impl Registry {
    /// Discover plugins in `dirs` (every shared library there) and in `default_dir` (only
    /// the built-in `libmust_skill_*` files). A missing or unreadable folder named by the
    /// user is a usage error; a bad file inside one is recorded in `errors`.
    pub fn discover(dirs: &[PathBuf], default_dir: Option<&Path>) -> anyhow::Result<Registry> {
        Registry::discover_placed(dirs, default_dir, Placement::IN_PROCESS)
    }

    /// [`discover`](Registry::discover), each plugin placed in process or in children of its
    /// own by `placement`. An isolated file is loaded only by its child: a plugin that
    /// crashes while loading is then a failed file, not a failed host.
    pub fn discover_placed(
        dirs: &[PathBuf],
        default_dir: Option<&Path>,
        placement: Placement,
    ) -> anyhow::Result<Registry> {
        let builtin_dir = default_dir.and_then(|d| d.canonicalize().ok());
        let mut files = Vec::new();
        for dir in dirs {
            if !dir.is_dir() {
                anyhow::bail!(
                    "plugin folder {} does not exist or is not a folder",
                    dir.display()
                );
            }
            files.extend(candidates(dir, false)?);
        }
        if let Some(dir) = default_dir
            && dir.is_dir()
        {
            files.extend(candidates(dir, true)?);
        }
        // One file reached by two spellings (`--plugins target/release` and the default
        // folder) is one plugin, not a duplicate of itself.
        let mut seen = Vec::new();
        files.retain(|f| {
            let key = f.canonicalize().unwrap_or_else(|_| f.clone());
            let new = !seen.contains(&key);
            seen.push(key);
            new
        });
        let isolated: Vec<bool> = files
            .iter()
            .map(|path| {
                let builtin = path
                    .canonicalize()
                    .ok()
                    .and_then(|p| p.parent().map(Path::to_path_buf))
                    .is_some_and(|p| Some(&p) == builtin_dir.as_ref());
                match placement.isolation {
                    Isolation::None => false,
                    Isolation::External => !builtin,
                    Isolation::All => true,
                }
            })
            .collect();
        let out_of_process: Vec<PathBuf> = files
            .iter()
            .zip(&isolated)
            .filter(|(_, i)| **i)
            .map(|(p, _)| p.clone())
            .collect();
        let mut opened = load_isolated(&out_of_process, placement.limits)?.into_iter();
        let mut reg = Registry::default();
        for (path, isolated) in files.into_iter().zip(isolated) {
            let loaded = if isolated {
                opened.next().expect("one result a file")
            } else {
                load(&path)
            };
            match loaded {
                Ok(plugin) => {
                    if let Some(first) = reg.plugins.iter().find(|p| p.name() == plugin.name()) {
                        reg.errors.push(LoadError {
                            reason: format!(
                                "skill `{}` is already provided by {}",
                                plugin.name(),
                                first.path.display()
                            ),
                            path,
                            duplicate: true,
                        });
                    } else {
                        reg.plugins.push(plugin);
                    }
                }
                Err(reason) => reg.errors.push(LoadError {
                    path,
                    reason,
                    duplicate: false,
                }),
            }
        }
        Ok(reg)
    }

    pub fn get(&self, name: &str) -> Option<&Plugin> {
        self.plugins.iter().find(|p| p.name() == name)
    }

    /// Why `name` is not here, in words: the skills that are, and the files that could not
    /// be loaded (one of them may be the plugin meant).
    pub fn missing(&self, name: &str) -> String {
        let known: Vec<&str> = self.plugins.iter().map(|p| p.name()).collect();
        let mut why = format!(
            "skill `{name}` is not provided by any plugin (found: {})",
            if known.is_empty() {
                "none".to_string()
            } else {
                known.join(", ")
            }
        );
        let failed: Vec<String> = self
            .errors
            .iter()
            .filter(|e| !e.duplicate)
            .map(|e| e.path.display().to_string())
            .collect();
        if !failed.is_empty() {
            why.push_str(&format!("; could not load: {}", failed.join(", ")));
        }
        why
    }
}

/// Open plugin files in child processes (see [`ChildPool::open_all`]): each a plugin, or
/// the reason in one line why it cannot be used. An error is only for a host that cannot
/// start children at all.
fn load_isolated(paths: &[PathBuf], limits: Limits) -> anyhow::Result<Vec<Result<Plugin, String>>> {
    if paths.is_empty() {
        return Ok(Vec::new());
    }
    let zygote = isolate::zygote()?;
    let opened = ChildPool::open_all(zygote, paths, limits);
    Ok(paths
        .iter()
        .zip(opened)
        .map(|(path, opened)| match opened {
            Ok((
                pool,
                Hello::Plugin {
                    api_version,
                    descriptor,
                },
            )) => Ok(Plugin {
                path: path.to_path_buf(),
                api_version,
                backend: Backend::Isolated(pool),
                descriptor,
            }),
            Ok((_, Hello::Refused(reason))) => Err(reason),
            Err(reason) => Err(format!("failed while loading: {reason}")),
        })
        .collect())
}

/// Load one plugin file into this process, or say in one line why not.
pub fn load(path: &Path) -> Result<Plugin, String> {
    let lib = RawLibrary::load_at(path).map_err(|e| {
        format!(
            "not a loadable shared library ({})",
            first_line(&e.to_string())
        )
    })?;
    // SAFETY: the symbol, when present, is the `ApiVersion` static that `export_skill!`
    // emits; a `#[repr(C)]` pair of u32 that is valid for any bit pattern.
    let version: ApiVersion = unsafe {
        // A symbol's address is the static itself.
        match lib.get::<*const ApiVersion>(API_VERSION_SYMBOL) {
            Ok(sym) => **sym,
            Err(_) => {
                std::mem::forget(lib);
                return Err("not a must skill plugin (no MUST_SKILL_API_VERSION symbol)".into());
            }
        }
    };
    if !API_VERSION.accepts(version) {
        std::mem::forget(lib);
        return Err(format!(
            "built against skill-api {version}, but this host speaks skill-api {API_VERSION}"
        ));
    }
    // SAFETY: abi_stable checks the header and the root module's layout before use.
    let header = unsafe { lib_header_from_raw_library(&lib) };
    // Never unloaded: objects made by the plugin may outlive any handle we keep.
    std::mem::forget(lib);
    let header = header
        .map_err(|e| format!("no abi_stable root module ({})", first_line(&e.to_string())))?;
    let mismatch = |e: abi_stable::library::LibraryError| {
        format!(
            "its ABI does not match this host (plugin skill-api {version}, host {API_VERSION}): {}",
            first_line(&e.to_string())
        )
    };
    // A plugin is checked against the layouts of the contract it says it was built against.
    let module = if version == (ApiVersion { major: 1, minor: 0 }) {
        Module::V1_0(
            header
                .init_root_module::<v1_0::SkillModRef>()
                .map_err(mismatch)?,
        )
    } else {
        Module::Current(header.init_root_module::<SkillModRef>().map_err(mismatch)?)
    };
    let mut probe = SkillHandle::construct(module, path)?;
    let descriptor = probe.descriptor_checked()?;
    Ok(Plugin {
        path: path.to_path_buf(),
        api_version: version,
        backend: Backend::Local(module),
        descriptor,
    })
}

fn first_line(s: &str) -> String {
    s.lines()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("")
        .trim()
        .to_string()
}

/// Check what a descriptor promises before anything relies on it.
pub fn validate(d: &SkillDescriptor) -> Result<(), String> {
    let name = d.name.as_str();
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
    {
        return Err(format!(
            "skill name `{name}` must be non-empty lowercase letters, digits or '-'"
        ));
    }
    if d.segments.is_empty() {
        return Err(format!("skill `{name}` declares no segments"));
    }
    if !(d.threshold > 0.0 && d.threshold <= 1.0) {
        return Err(format!(
            "skill `{name}` has threshold {} outside (0, 1]",
            d.threshold
        ));
    }
    if d.head.chunk_len == 0 || d.head.action_dim != 7 {
        return Err(format!(
            "skill `{name}` has head {}×{}; the cell's actions are 7-dimensional",
            d.head.chunk_len, d.head.action_dim
        ));
    }
    if d.step_limit == 0 {
        return Err(format!("skill `{name}` has a step limit of 0"));
    }
    Ok(())
}
