// Bake libtorch's folder into the `must` binary's rpath, so that it runs without
// LD_LIBRARY_PATH. `scripts/env.sh` sets LIBTORCH before any build.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{dir}/lib");
    }
}
