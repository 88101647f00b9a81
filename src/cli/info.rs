//! `info`: the adapters, the auto backend choice, and the chosen adapter's features and limits.

use clap::Args;

use super::AdapterArgs;
use crate::cpu::Cpu;
use crate::gpu::Gpu;
use crate::Result;

#[derive(Debug, Args)]
pub struct InfoArgs {
    #[command(flatten)]
    pub adapter: AdapterArgs,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

pub fn info(a: &InfoArgs) -> Result<()> {
    let choice = a.adapter.choice()?;
    let all = crate::gpu::device::enumerate(&choice)?;
    // What the commands without --cpu/--gpu and the bindings' device "auto" run on.
    let auto = if a.adapter.gpu {
        crate::gpu::device::AutoPick {
            backend: "gpu",
            adapter: None,
            reason: "--gpu".into(),
        }
    } else {
        crate::gpu::device::auto_pick(&choice)?
    };
    let gpu = Gpu::new(&choice);
    if a.json {
        let v = serde_json::json!({
            "adapters": all,
            "auto": auto,
            "chosen": gpu.as_ref().ok().map(|g| &g.info),
            "error": gpu.as_ref().err().map(|e| e.to_string()),
            "cpu_bf16": Cpu::bf16_path(),
        });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return gpu.map(|_| ());
    }
    println!("adapters:");
    for s in &all {
        println!(
            "  [{}] {} ({}, {}) {}",
            s.index, s.name, s.backend, s.device_type, s.driver
        );
    }
    println!(
        "auto (the model commands without --cpu/--gpu, device \"auto\" in C and Python): {} ({})",
        if auto.gpu() {
            "the GPU path"
        } else {
            "the CPU backend"
        },
        auto.reason
    );
    println!("CPU backend bf16 (--precision bf16): {}", Cpu::bf16_path());
    let g = gpu?;
    let i = &g.info;
    println!(
        "chosen: [{}] {} ({}) (the GPU path: validate, bench --kernels, --gpu, device \"gpu\")",
        i.adapter.index, i.adapter.name, i.adapter.backend
    );
    println!(
        "features: shader-f16 {}, subgroups {} (size {}..{}), timestamps {}, parameters via {} (SAMATCHER_PARAMS)",
        i.shader_f16,
        i.subgroups,
        i.subgroup_min_size,
        i.subgroup_max_size,
        i.timestamps,
        i.params.name()
    );
    let configs: Vec<String> = i.coop_configs.iter().map(|c| c.to_string()).collect();
    println!(
        "cooperative matrices: {}{}",
        i.cooperative_matrix,
        if configs.is_empty() {
            String::new()
        } else {
            format!(" ({})", configs.join(", "))
        }
    );
    println!(
        "gemm variants: tiled yes, subgroup {}, simt yes, coop {}{}",
        if i.subgroups && i.subgroup_min_size == 8 && i.subgroup_max_size == 8 {
            "yes"
        } else {
            "no"
        },
        match i.coop_unsupported() {
            None => format!("yes ({0}x{0} f16->f32)", i.coop_f16_size().unwrap_or(0)),
            Some(why) => format!("not supported here ({why})"),
        },
        i.gemm_override
            .map(|g| format!("; forced: {}", g.name()))
            .unwrap_or_default()
    );
    println!(
        "precision: {} (SAMATCHER_PRECISION; f16 {})",
        i.precision,
        if i.shader_f16 {
            "available: f16 linear/conv weights"
        } else {
            "not supported here: no SHADER_F16"
        }
    );
    println!(
        "limits: storage binding {} MiB, buffer {} MiB, workgroup storage {} KiB, {} invocations/workgroup, {} workgroups/dim, immediates {} B, offset alignment {} B",
        i.max_storage_binding >> 20,
        i.max_buffer_size >> 20,
        i.max_workgroup_storage >> 10,
        i.max_invocations_per_workgroup,
        i.max_workgroups_per_dim,
        i.max_immediate_size,
        i.storage_offset_alignment
    );
    Ok(())
}
