//! `hil-zenoh`: the Zenoh bridge's two sides (`plant`, `controller`); a thin main over
//! [`hil_zenoh::cli`].

fn main() {
    let cli: hil_zenoh::cli::Cli = runtime::process::parse_args();
    let code = runtime::process::exit_code("hil-zenoh", hil_zenoh::cli::main_with(cli));
    std::process::exit(code);
}
