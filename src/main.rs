//! The `voxmix` command: parse, init logging, run. The commands live in [`app`], on top of
//! the `voxmix` library.

mod app;

fn main() {
    // Output piped into a reader that stops early (`voxmix info V | head`) ends the process
    // quietly, as for other command-line tools, instead of a panic on the failed write.
    #[cfg(unix)]
    // SAFETY: restores the default disposition of SIGPIPE before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // The streamed passes allocate and free slab-sized buffers (tens of MiB) once per slab
    // on every thread. glibc serves blocks that large with fresh mmaps, and their page
    // faults and zeroing then cost as much as the passes' arithmetic: keep such blocks in
    // the heap and freed memory in the process for reuse (large whole-volume buffers of
    // the in-core paths still get their own mappings).
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only tunes the allocator; called before any thread exists.
    unsafe {
        // glibc caps the threshold at half its arena heap size (32 MiB on 64-bit) in some
        // versions and refuses larger values: fall back to the cap then.
        if libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30) != 0
            || libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) != 0
        {
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_TOP_PAD, 256 << 20);
        }
    }
    std::process::exit(app::main());
}
