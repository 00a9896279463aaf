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
    std::process::exit(app::main());
}
