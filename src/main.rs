//! The `voxmix` command: parse, init logging, run. Everything else lives in the library.

fn main() {
    std::process::exit(voxmix::cli::main());
}
