//! `plant-server` binary: a thin main over the library.

use clap::Parser;

fn main() {
    let args = plant_server::cli::Args::parse();
    match plant_server::cli::main_with(args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!(
                "plant-server: error: {}",
                runtime::describe_error(e.as_ref())
            );
            std::process::exit(2);
        }
    }
}
