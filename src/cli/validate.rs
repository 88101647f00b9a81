//! `validate`: every WGSL kernel against its CPU reference on the chosen adapter.

use clap::Args;

use super::AdapterArgs;
use crate::cpu::Cpu;
use crate::validate;
use crate::{Error, Result};

#[derive(Debug, Args)]
pub struct ValidateArgs {
    #[command(flatten)]
    pub adapter: AdapterArgs,
    /// Also run the official model's largest real shapes (needs a few GB).
    #[arg(long)]
    pub full: bool,
    /// The quick table: of each kernel variant and op, only the smallest case (every shader
    /// compiled and checked once; for slow adapters such as software rasterisers).
    #[arg(long, conflicts_with = "full")]
    pub quick: bool,
    /// Seed of the random inputs (default: fixed 42 for reproducible tables).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

pub fn validate_cmd(a: &ValidateArgs) -> Result<()> {
    let gpu = a.adapter.open()?;
    let cpu = Cpu::new();
    let list = if a.quick {
        validate::quick_cases()
    } else {
        validate::cases(a.full)
    };
    let mut rows = Vec::new();
    if !a.json {
        println!("validate on {} (seed {})", gpu.adapter_name(), a.seed);
        println!(
            "{:<12} {:<58} {:>10} {:>8} {:>7} {:>9}",
            "kernel", "shape", "rel.err", "tol", "verdict", "gpu ms"
        );
    }
    for (i, c) in list.iter().enumerate() {
        let o = validate::run_case(&gpu, &cpu, c, a.seed.wrapping_add(i as u64));
        if !a.json {
            println!(
                "{:<12} {:<58} {:>10.2e} {:>8.0e} {:>7} {:>9.2} {}",
                o.kernel,
                o.label,
                o.rel_err,
                o.tol,
                o.verdict(),
                o.gpu_ms,
                o.note
            );
        }
        rows.push(o);
    }
    let failed = rows.iter().filter(|o| o.supported && !o.pass).count();
    let unsupported = rows.iter().filter(|o| !o.supported).count();
    let passed = rows.iter().filter(|o| o.pass).count();
    if a.json {
        let v = serde_json::json!({ "adapter": gpu.info.adapter, "seed": a.seed, "cases": rows,
            "passed": passed, "failed": failed, "not_supported": unsupported });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    } else {
        println!(
            "{} cases, {} passed, {} failed, {} not supported here",
            rows.len(),
            passed,
            failed,
            unsupported
        );
    }
    if failed > 0 {
        return Err(Error::Other(format!(
            "{failed} kernel case(s) failed validation"
        )));
    }
    Ok(())
}
