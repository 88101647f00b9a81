//! The on-disk pipeline cache (cold start): written on drop, loaded by the next process's
//! `Gpu`, and a corrupt or foreign file is ignored, the op still runs correctly and a valid
//! cache is written back. Under `CI=true` a missing adapter fails the test.

mod support;

use samatcher::backend::Backend;
use samatcher::gpu::pcache::{self, CacheState};
use samatcher::gpu::Gpu;

fn run_op(gpu: &Gpu) {
    let x: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5 - 7.0).collect();
    let t = gpu.upload(&[10, 100], &x).unwrap();
    let y = gpu.download(&gpu.affine(&t, 2.0, 1.0).unwrap()).unwrap();
    for (a, b) in y.iter().zip(&x) {
        assert_eq!(*a, 2.0 * b + 1.0);
    }
}

#[test]
fn corrupt_and_foreign_cache_files_are_ignored_and_rebuilt() {
    let dir = std::env::temp_dir().join(format!("samatcher-pcache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // This binary has one test: nothing else reads the environment concurrently.
    std::env::set_var("SAMATCHER_PIPELINE_CACHE", &dir);
    let Some(gpu) = support::gpu_or_skip() else {
        return;
    };
    let (state, file) = gpu.pipeline_cache();
    let Some(file) = file else {
        // Only Vulkan has PIPELINE_CACHE in wgpu 30: say so loudly and check the off state.
        eprintln!("\n*** pipeline cache unsupported here: {state:?} ***\n");
        assert!(matches!(state, CacheState::Disabled(_)), "{state:?}");
        run_op(&gpu);
        return;
    };
    assert_eq!(state, CacheState::Empty, "fresh directory");
    let key = pcache::key(&gpu.info);
    run_op(&gpu);
    drop(gpu);
    let valid = std::fs::read(&file).expect("cache written on drop");
    assert!(pcache::decode(&key, &valid).is_ok(), "a valid envelope");

    // A second process (here: a second Gpu) loads it.
    let gpu = Gpu::from_env().unwrap();
    assert!(
        matches!(gpu.pipeline_cache().0, CacheState::Loaded(_)),
        "{:?}",
        gpu.pipeline_cache().0
    );
    run_op(&gpu);
    drop(gpu);

    let bad: [(&str, Vec<u8>); 4] = [
        (
            "garbage",
            b"this is not a pipeline cache at all".repeat(100),
        ),
        ("truncated", valid[..valid.len() / 2].to_vec()),
        ("flipped payload byte", {
            let mut v = valid.clone();
            let n = v.len();
            v[n - 1] ^= 0x5a;
            v
        }),
        (
            "foreign key",
            pcache::encode("another adapter | other driver", b"payload"),
        ),
    ];
    for (what, bytes) in bad {
        std::fs::write(&file, &bytes).unwrap();
        let gpu = Gpu::from_env().unwrap();
        let st = gpu.pipeline_cache().0;
        assert!(matches!(st, CacheState::Ignored(_)), "{what}: {st:?}");
        println!("{what}: {st:?}");
        run_op(&gpu);
        drop(gpu);
        let back = std::fs::read(&file).unwrap();
        assert!(
            pcache::decode(&key, &back).is_ok(),
            "{what}: a valid cache is written back"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
