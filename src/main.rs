//! The `voxmix` command: parse, init logging, run. The commands live in [`app`], on top of
//! the `voxmix` library.

mod app;

fn main() {
    std::process::exit(app::main());
}
