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

`--bf16` runs the forward under `torch.autocast("cpu", dtype=torch.bfloat16)` (PyTorch's fastest
CPU mode); `--inputs FILE` takes `input.img0/1` from a safetensors file (`--write-inputs FILE`
writes the fixed pattern to one, for `samatcher forward --inputs`); `--save FILE` writes the
outputs (`output.masks`, `output.boxes0/1`, f32) for `--compare`.

`--golden FILE` (a golden file of `tests/data`, e.g. the merged `tiny_cosine_seed7`): the model
from the file's own resolved config (metadata `config` → `model_cfg`), its weights and inputs;
prints the fp32 and the bf16-autocast forward's errors against the file's `output.*`
(max |diff| / max |ref|), the anchor of the bf16 golden test.

`--compare REF OTHER...`: the errors of each OTHER outputs file against REF.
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
    ap.add_argument("--samatcher", help="path of a clone of TwSphinx54/SAMatcher (needed to run the model)")
    ap.add_argument("--weights", help="safetensors file (official state_dict names; needed to time)")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--config", default="configs/sam2.1/sam2.1_hiera_l_sammatcher.yaml",
                    help="hydra config of the official repo (relative to its src/)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--whole-process", action="store_true",
                    help="keep the peak RSS mark of the load (default: reset it before the forwards)")
    ap.add_argument("--bf16", action="store_true", help="torch.autocast('cpu', dtype=torch.bfloat16)")
    ap.add_argument("--inputs", help="safetensors file with input.img0/1 (default: the fixed pattern)")
    ap.add_argument("--write-inputs", metavar="FILE", help="write the fixed pattern (--size) and exit")
    ap.add_argument("--size", type=int, default=1024, help="image size for --write-inputs")
    ap.add_argument("--save", metavar="FILE", help="write the last forward's outputs (f32 safetensors)")
    ap.add_argument("--golden", metavar="FILE", help="a golden file: fp32 and bf16 errors vs its outputs")
    ap.add_argument("--compare", nargs="+", metavar="FILE", help="REF OTHER...: errors vs REF")
    a = ap.parse_args()
    if a.write_inputs:
        return write_inputs(a.write_inputs, a.size)
    if a.compare:
        return compare(a.compare)
    if not a.samatcher or not (a.weights or a.golden):
        sys.exit("--samatcher and --weights (or --golden) are needed to run the model")
    if a.threads < 1 or a.iters < 1:
        sys.exit("--threads and --iters must be at least 1")
    repo = os.path.abspath(os.path.expanduser(a.samatcher))
    if not os.path.isfile(os.path.join(repo, "src", "build_sam.py")):
        sys.exit(f"{repo}: not a clone of TwSphinx54/SAMatcher (no src/build_sam.py)")
    if a.golden:
        return golden(a, repo)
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

    if a.inputs:
        t = load_file(a.inputs)
        img0, img1 = t["input.img0"], t["input.img1"]
        if tuple(img0.shape) != (1, 3, size, size):
            sys.exit(f"{a.inputs}: input.img0 is {tuple(img0.shape)}, the model takes (1, 3, {size}, {size})")
    else:
        img0, img1 = pattern(size)
    load_rss = vm_hwm()
    reset = False if a.whole_process else reset_hwm()
    times = []
    boxes = None
    last = None
    with torch.inference_mode():
        for i in range(a.iters):
            t = time.time()
            masks, (b0, b1) = run(model, img0, img1, a.bf16)
            dt = time.time() - t
            times.append(dt)
            boxes = b0.reshape(-1).tolist()
            last = outputs(masks, b0, b1)
            del masks, b0, b1
            if not a.json:
                print(f"  forward {i + 1}: {dt:.2f} s", flush=True)
    fwd_rss = vm_hwm()
    if a.save:
        from safetensors.torch import save_file
        save_file(last, a.save)
    med = statistics.median(times)
    res = {
        "torch": torch.__version__, "threads": a.threads, "image_size": size,
        "mode": "bf16 autocast" if a.bf16 else "fp32",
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
        print(f"PyTorch {torch.__version__} CPU {res['mode']}, {a.threads} threads, image {size}: load {load_s:.1f}s, "
              f"{len(loaded)} weights from the file ({len(missing)} official params not in it; "
              f"of those read by the forward: {len(not_loaded_but_run)}), peak RSS after load {gb(load_rss)}")
        print(f"  forward median {med:.2f} s, min {min(times):.2f} s over {len(times)}; peak RSS {gb(fwd_rss)} "
              + ("(during the forwards)" if reset else "(whole process)"))
        print(f"  boxes0 {boxes}")
    if not_loaded_but_run:
        sys.exit(f"the file lacks {len(not_loaded_but_run)} weights the forward reads, e.g. {not_loaded_but_run[:5]}")


def pattern(size):
    """The fixed input pattern of `samatcher bench`: ((i*7919) % 255)/255 and its reverse."""
    import torch
    idx = torch.arange(3 * size * size, dtype=torch.int64)
    img0 = ((idx * 7919) % 255).to(torch.float32) / 255.0
    img1 = img0.flip(0)
    return img0.reshape(1, 3, size, size), img1.reshape(1, 3, size, size).contiguous()


def write_inputs(path, size):
    from safetensors.torch import save_file
    img0, img1 = pattern(size)
    save_file({"input.img0": img0.contiguous(), "input.img1": img1}, path)
    print(f"wrote the {size}x{size} input pattern to {path}")


def run(model, img0, img1, bf16):
    import torch
    if bf16:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return model(img0, img1)
    return model(img0, img1)


def outputs(masks, b0, b1):
    import torch
    return {"output.masks": masks.detach().float().contiguous(),
            "output.boxes0": b0.detach().float().reshape(1, 4).contiguous(),
            "output.boxes1": b1.detach().float().reshape(1, 4).contiguous()}


def rel_err(got, want):
    """max |got - want| / max |want|; infinite where got is not finite (NaN never passes)."""
    import torch
    got, want = got.double().reshape(-1), want.double().reshape(-1)
    if got.shape != want.shape or not torch.isfinite(got).all():
        return float("inf")
    return float((got - want).abs().max() / want.abs().max().clamp_min(1e-30))


def compare(files):
    from safetensors.torch import load_file
    ref = load_file(files[0])
    for f in files[1:]:
        o = load_file(f)
        errs = {k: rel_err(o[k], ref[k]) for k in ("output.masks", "output.boxes0", "output.boxes1")}
        print(f"{f} vs {files[0]}: " + ", ".join(f"{k.split('.')[1]} {v:.3e}" for k, v in errs.items()))


def golden(a, repo):
    """fp32 and bf16-autocast errors of the official model against a golden file's outputs."""
    import torch
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from safetensors import safe_open
    from safetensors.torch import load_file
    torch.set_num_threads(a.threads)
    torch.set_grad_enabled(False)
    with safe_open(a.golden, "pt") as f:
        meta = json.loads((f.metadata() or {}).get("config", "{}"))
    if meta.get("attn_variant") == "flash":
        # The flash variant's single blocks: plain softmax(QK^T/sqrt(d))V (what flash-attn
        # computes), here in f32 on the operands as given (bf16 under autocast).
        import types
        def flash_attn_func(q, k, v, dropout_p=0.0):
            qf, kf, vf = (t.float().transpose(1, 2) for t in (q, k, v))
            o = torch.nn.functional.scaled_dot_product_attention(qf, kf, vf)
            return o.transpose(1, 2).to(q.dtype)
        sys.modules["flash_attn"] = types.SimpleNamespace(flash_attn_func=flash_attn_func)
    sys.path.insert(0, repo)
    import src  # noqa: F401
    if "model_cfg" not in meta:
        sys.exit(f"{a.golden}: no resolved model config in its metadata (config -> model_cfg)")
    model = instantiate(OmegaConf.create(meta["model_cfg"]), _recursive_=True)
    if meta.get("fuser_args"):
        # The official model builds its fuser with fixed depths and heads; a golden file at a
        # smaller config records the ones it used (the other arguments as the official code).
        from src.modeling.prompter.symswinfuser import SymSwinFuser
        model.fuser = SymSwinFuser(
            feat_size=model.image_size // 16, feat_chan=model.sam_prompt_encoder.embed_dim,
            mlp_ratio=4.0, qkv_bias=True, drop_rate=0.1, attn_drop_rate=0.1, drop_path_rate=0.1,
            double_attn_type="cosine", single_attn_type="flash", **meta["fuser_args"])
    model = model.eval()
    t = load_file(a.golden)
    sd = {k: v for k, v in t.items() if not k.split(".")[0] in ("input", "output", "inter", "dloc")}
    _, unexpected = model.load_state_dict(sd, strict=False)
    if unexpected:
        sys.exit(f"{len(unexpected)} weights of the file are not in the model, e.g. {unexpected[:5]}")
    res = {"golden": os.path.basename(a.golden), "attn_variant": meta.get("attn_variant")}
    with torch.inference_mode():
        for mode, bf16 in (("fp32", False), ("bf16", True)):
            masks, (b0, b1) = run(model, t["input.img0"], t["input.img1"], bf16)
            o = outputs(masks, b0, b1)
            res[mode] = {k.split(".")[1]: rel_err(o[k], t[k]) for k in o}
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        for mode in ("fp32", "bf16"):
            e = res[mode]
            print(f"{res['golden']} PyTorch {torch.__version__} {mode}: masks {e['masks']:.3e}, "
                  f"boxes0 {e['boxes0']:.3e}, boxes1 {e['boxes1']:.3e} (max|diff| / max|ref| vs the file)")


if __name__ == "__main__":
    main()
