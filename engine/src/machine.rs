//! Process-wide settings of the floating-point unit and the allocator that the forward
//! passes (plain Rust or libtorch) and training run faster under; `main` calls both first.

/// Flush denormal floats to zero (FTZ and DAZ) on this thread and every thread it starts
/// afterwards, libtorch's pool included (threads inherit the floating-point environment).
/// Without it a training run slowed from 0.08 to 0.22 s a step over a few thousand steps on
/// two cores (underflowing values, e.g. of a sharpening keypoint softmax, take x86's slow
/// denormal path). Call it first thing in `main`. Values below 1.2e-38 become
/// zero, which changes no result this model can tell apart.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    #[allow(deprecated)]
    // SAFETY: MXCSR's FTZ (bit 15) and DAZ (bit 6) flags only change how denormals round;
    // every x86_64 CPU has SSE2 and both flags.
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | (1 << 15) | (1 << 6));
    }
}

/// Keep the memory libtorch frees for its next tensors rather than handing it back to the
/// kernel at once. glibc serves an allocation above its `mmap` threshold (128 KiB at
/// first) with a fresh mapping and unmaps it on free, and trims the top of its heaps as
/// soon as 128 KiB lie free there: a forward pass at batch 16 allocates activations of
/// several hundred KiB each, so every pass faulted in and zeroed its pages anew. Here
/// allocations up to 32 MiB (glibc's largest threshold) come from the heaps, and a heap
/// keeps up to 256 MiB free before it is trimmed. Inference at batch 16 went from 15–17
/// to 9–11 ms a pass, at batch 64 from 48–51 to 30–39 ms (docs/experiments.md); training
/// and batch 1 did not change beyond the noise, nor can any result, as only where the
/// bytes live does. Call it first thing in `main`. Each setting alone was slower: fixing
/// one disables glibc's adjustment of the other.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes the allocator's thresholds; it is called before any
    // thread but the main one exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}
