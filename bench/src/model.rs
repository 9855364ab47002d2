//! `hil bench model`: nanoseconds per RK4 step of each plant model, and what that costs of a
//! core at the fastest cycle the runtime is meant for.

/// `hil bench model` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Steps per model.
    #[arg(long, default_value_t = 200_000)]
    pub steps: u32,
}

/// `hil bench model`: prints one table row per model.
pub fn run_model(args: &ModelArgs) -> anyhow::Result<i32> {
    println!("| model | ns per RK4 step | % of a core at 20 kHz x 4 substeps |");
    println!("| --- | --- | --- |");
    for model in models::MODEL_NAMES {
        let ns = models::bench_ns_per_step(model, args.steps)?;
        println!(
            "| {model} | {ns:.1} | {:.2} |",
            ns * 4.0 * 20_000.0 / 1e9 * 100.0
        );
    }
    Ok(runtime::process::EXIT_OK)
}
