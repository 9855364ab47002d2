//! `controller` binary: a thin main over the library.

use clap::Parser;

fn main() {
    let args = controllers::cli::Args::parse();
    match controllers::cli::main_with(args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("controller: error: {}", runtime::describe_error(e.as_ref()));
            std::process::exit(2);
        }
    }
}
