//! Nothing but dependencies (its `Cargo.toml` says why): the `must` binary depends on it in
//! both its builds.
