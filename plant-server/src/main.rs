//! `plant-server` binary: a thin main over the library.

fn main() {
    let args = runtime::process::parse_args::<plant_server::cli::Args>();
    let result = plant_server::cli::main_with(args);
    std::process::exit(runtime::process::exit_code("plant-server", result));
}
