//! `hil-live`: the live view over the Foxglove WebSocket protocol; a thin main over
//! [`hil_live::cli`].

fn main() {
    let cli: hil_live::cli::Cli = runtime::process::parse_args();
    let code = runtime::process::exit_code("hil-live", hil_live::cli::main_with(cli));
    std::process::exit(code);
}
