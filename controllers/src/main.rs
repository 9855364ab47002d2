//! `controller` binary: a thin main over the library.

fn main() {
    let args = runtime::process::parse_args::<controllers::cli::Args>();
    let result = controllers::cli::main_with(args);
    std::process::exit(runtime::process::exit_code("controller", result));
}
