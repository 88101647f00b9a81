#!/usr/bin/env python3
"""Times the official SAMatcher PyTorch forward on the CPU with the same weights as
`samatcher bench --cpu-only --model random --full`.

The model is built from the official code (TwSphinx54/SAMatcher, its own `src/` package and
hydra config `configs/sam2.1/sam2.1_hiera_l_sammatcher.yaml`): clone it yourself and pass its
path. Nothing of it is vendored here. The weights come from a safetensors file under the
official state_dict names, written by our side:

    samatcher bench --cpu-only --model random --full --cosine-fuser \
        --write-model /tmp/full_seed7.safetensors --iters 1

(`--cosine-fuser`: without flash-attn, i.e. on a CPU, the official fuser's single blocks run
cosine attention with a `logit_scale`; the random file then carries those keys too, so both
sides compute the same function.)

One process = one thread count, so that the peak RSS (VmHWM of /proc/self/status) is its own.
The inputs are the same fixed pattern `bench` uses: ((i*7919) % 255)/255 and its reverse.

    python scripts/bench_pytorch.py --samatcher ~/SAMatcher --weights /tmp/full_seed7.safetensors \
        --threads 2 --iters 3
"""
import argparse
import json
import os
import statistics
import sys
import time


def vm_hwm():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samatcher", required=True, help="path of a clone of TwSphinx54/SAMatcher")
    ap.add_argument("--weights", required=True, help="safetensors file (official state_dict names)")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--config", default="configs/sam2.1/sam2.1_hiera_l_sammatcher.yaml",
                    help="hydra config of the official repo (relative to its src/)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.threads < 1 or a.iters < 1:
        sys.exit("--threads and --iters must be at least 1")
    repo = os.path.abspath(os.path.expanduser(a.samatcher))
    if not os.path.isfile(os.path.join(repo, "src", "build_sam.py")):
        sys.exit(f"{repo}: not a clone of TwSphinx54/SAMatcher (no src/build_sam.py)")
    if not os.path.isfile(a.weights):
        sys.exit(f"{a.weights}: no such file")

    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file

    torch.set_num_threads(a.threads)
    torch.set_grad_enabled(False)
    sys.path.insert(0, repo)
    import src  # noqa: F401  (initialises the official hydra config module)
    from src.build_sam import build_sam2

    t0 = time.time()
    model = build_sam2(a.config, ckpt_path=None, device="cpu", mode="eval")
    with safe_open(a.weights, "pt") as f:
        meta = f.metadata() or {}
    sd = load_file(a.weights)
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if unexpected:
        sys.exit(f"{len(unexpected)} weights of the file are not in the official model, e.g. {unexpected[:5]}")
    # The file holds what the forward reads; the official model also has never-run modules
    # (memory attention/encoder, object pointers, ...), which keep their initial values.
    loaded = set(sd)
    # Deterministic buffers (RoPE frequencies, shifted-window masks) are built at init as
    # our loader builds them; the prompt encoder runs only its dense PE (no prompts).
    run_prefixes = ("image_encoder.", "fuser.", "sam_mask_decoder.", "sam_prompt_encoder.pe_layer.",
                    "sparse_lemb.", "dense_lemb")
    derived = (".rope.inv_freq", "attn_mask")
    not_loaded_but_run = [k for k in missing if k.startswith(run_prefixes) and not k.endswith(derived)]
    del sd
    size = model.image_size
    cfg = json.loads(meta.get("samatcher.config", "{}") or "{}")
    if cfg.get("image_size") not in (None, size):
        sys.exit(f"weights are for image_size {cfg.get('image_size')}, the official model has {size}")
    load_s = time.time() - t0

    n = 3 * size * size
    idx = torch.arange(n, dtype=torch.int64)
    img0 = ((idx * 7919) % 255).to(torch.float32) / 255.0
    img1 = img0.flip(0)
    img0 = img0.reshape(1, 3, size, size)
    img1 = img1.reshape(1, 3, size, size).contiguous()
    load_rss = vm_hwm()
    reset = reset_hwm()
    times = []
    boxes = None
    with torch.inference_mode():
        for i in range(a.iters):
            t = time.time()
            masks, (b0, b1) = model(img0, img1)
            dt = time.time() - t
            times.append(dt)
            boxes = b0.reshape(-1).tolist()
            del masks, b0, b1
            if not a.json:
                print(f"  forward {i + 1}: {dt:.2f} s", flush=True)
    fwd_rss = vm_hwm()
    med = statistics.median(times)
    res = {
        "torch": torch.__version__, "threads": a.threads, "image_size": size,
        "weights_loaded": len(loaded), "official_params_not_in_file": len(missing),
        "run_params_not_in_file": not_loaded_but_run, "load_s": load_s,
        "forward_s": times, "forward_s_median": med, "forward_s_min": min(times),
        "peak_rss_load_bytes": load_rss, "peak_rss_forward_bytes": fwd_rss, "peak_rss_reset": reset,
        "boxes0": boxes,
    }
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        gb = lambda b: "n/a" if b is None else f"{b / 1e9:.2f} GB"
        print(f"PyTorch {torch.__version__} CPU, {a.threads} threads, image {size}: load {load_s:.1f}s, "
              f"{len(loaded)} weights from the file ({len(missing)} official params not in it; "
              f"of those read by the forward: {len(not_loaded_but_run)}), peak RSS after load {gb(load_rss)}")
        print(f"  forward median {med:.2f} s, min {min(times):.2f} s over {len(times)}; peak RSS {gb(fwd_rss)} "
              + ("(during the forwards)" if reset else "(whole process)"))
        print(f"  boxes0 {boxes}")
    if not_loaded_but_run:
        sys.exit(f"the file lacks {len(not_loaded_but_run)} weights the forward reads, e.g. {not_loaded_but_run[:5]}")


if __name__ == "__main__":
    main()
