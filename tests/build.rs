//! Marks a machine with an NVIDIA driver (`cfg(cuda_present)`), so that the CUDA tests run
//! there and are reported as ignored, by name, everywhere else.

fn main() {
    println!("cargo:rustc-check-cfg=cfg(cuda_present)");
    println!("cargo:rerun-if-changed=/proc/driver/nvidia/version");
    if std::path::Path::new("/proc/driver/nvidia/version").exists() {
        println!("cargo:rustc-cfg=cuda_present");
    }
}
