"""The samatcher Python package: forward parity against the golden file (1e-4), covis against
the `samatcher covis` command line for the same pair, bad inputs as exceptions, threads."""

import json
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import samatcher
from conftest import GOLDEN, IMAGES, ROOT, array, decode_png, read_safetensors, run_cli

TOL = 1e-4


def max_rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    d = np.max(np.abs(a - b))
    return float("inf") if np.isnan(d) else d / max(np.max(np.abs(b)), 1e-30)


def devices(gpu_ok):
    return ["cpu"] + (["gpu"] if gpu_ok else [])


def test_forward_matches_golden_and_cli(golden, cli, gpu_ok, tmp_path):
    path, t = golden
    img0, img1 = array(t["input.img0"]), array(t["input.img1"])
    for dev in devices(gpu_ok):
        m = samatcher.Model(path, device=dev)
        assert m.backend == dev and m.image_size == img0.shape[-1]
        out = m.forward(img0, img1)
        for k in ("masks", "boxes0", "boxes1"):
            ref = array(t[f"output.{k}"])
            assert out[k].dtype == np.float32 and out[k].shape == ref.shape
            e = max_rel(out[k], ref)
            print(f"{dev}: {k} vs golden max rel {e:.2e}")
            assert e <= TOL, (dev, k, e)
        # (3,S,S) inputs and non-contiguous views give the same numbers.
        single = m.forward(img0[0], img1[0])
        assert np.array_equal(single["masks"], out["masks"][:1])
        nc0 = np.ascontiguousarray(img0.transpose(0, 1, 3, 2)).transpose(0, 1, 3, 2)
        assert not nc0.flags["C_CONTIGUOUS"]
        assert np.array_equal(m.forward(nc0, img1)["masks"], out["masks"])
        # `samatcher forward` on the same inputs writes the same bits.
        out_st = tmp_path / f"out-{dev}.safetensors"
        flags = ["--cpu"] if dev == "cpu" else ["--gpu"]
        run_cli(cli, "forward", "--model", path, "--inputs", path, "-o", out_st, *flags)
        c, _ = read_safetensors(out_st)
        for k in ("masks", "boxes0", "boxes1"):
            assert np.array_equal(array(c[f"output.{k}"]), out[k]), (dev, k)


def test_covis_matches_cli(golden, cli, gpu_ok, tmp_path):
    path, _ = golden
    p0, p1 = IMAGES / "slambook_1.png", IMAGES / "slambook_3.png"
    for dev in devices(gpu_ok):
        m = samatcher.Model(str(path), device=dev)
        r = m.covis(p0, p1)
        d = tmp_path / f"cli-{dev}"
        flags = ["--cpu"] if dev == "cpu" else ["--gpu"]
        run_cli(cli, "covis", "--model", path, p0, p1, "-o", d, "--raw", *flags)
        js = json.loads((d / "result.json").read_text())
        raw, _ = read_safetensors(d / "raw.safetensors")
        for v in (0, 1):
            mask = getattr(r, f"mask{v}")
            soft = array(raw[f"orig.mask{v}"])
            assert mask.dtype == np.uint8 and mask.shape == soft.shape == (240, 320)
            # The same bytes as the command line's mask{v}.png (round(P * 255)).
            assert np.array_equal(mask, decode_png(d / f"mask{v}.png"))
            assert np.max(np.abs(mask / 255.0 - soft)) <= 0.5 / 255 + 1e-6
            assert np.array_equal(getattr(r, f"box{v}"), np.float32(js[f"bbox{v}"]))
            assert np.array_equal(getattr(r, f"refined_box{v}"), np.float32(js[f"refined_bbox{v}"]))
            s = js["views"][v]["scores"]
            assert r.scores[v]["mask_token"] == s["mask_token"]
            assert np.float32(r.scores[v]["iou_selected"]) == np.float32(s["iou_selected"])
        assert r.degenerate == js["degenerate"]
        assert set(r.timings) >= {"forward_ms", "total_ms"}
        # Decoded arrays give the same result as the paths.
        a, b = decode_png(p0), decode_png(p1)
        ra = m.covis(a, b)
        assert np.array_equal(ra.mask0, r.mask0) and np.array_equal(ra.box1, r.box1)
        # bgr / stride reach the engine (BGR input = RGB of the channel-swapped image).
        rb = m.covis(a, b, bgr=True, stride=16)
        rs = m.covis(np.ascontiguousarray(a[..., ::-1]), np.ascontiguousarray(b[..., ::-1]), stride=16)
        assert np.array_equal(rb.mask0, rs.mask0)
        print(f"{dev}: {r}")


def test_embeddings_pair_like_covis_and_round_trip(golden, tmp_path):
    path, _ = golden
    p0, p1 = IMAGES / "slambook_1.png", IMAGES / "slambook_3.png"
    m = samatcher.Model(str(path), device="cpu")
    r = m.covis(p0, p1)
    e0, e1 = m.embed(p0), m.embed(decode_png(p1))
    assert e0.nbytes > 0 and len(e0.key["image_sha256"]) == 64
    rp = m.covis_pair(e0, e1)
    # The pair step on embeddings is the covis result, byte for byte (CPU backend).
    for v in (0, 1):
        assert np.array_equal(getattr(rp, f"mask{v}"), getattr(r, f"mask{v}"))
        assert np.array_equal(getattr(rp, f"box{v}"), getattr(r, f"box{v}"))
    assert rp.timings["embed_ms"] == 0 and rp.timings["pair_ms"] > 0
    # Saved and loaded: the same result; a file that is not an embedding is a ValueError.
    f = tmp_path / "e0.safetensors"
    e0.save(f)
    back = samatcher.Embedding.load(m, f)
    assert back.key == e0.key
    assert np.array_equal(m.covis_pair(back, e1).mask0, r.mask0)
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ValueError, match="not an embedding"):
        m.load_embedding(f)
    # Other preprocessing: refused when paired; another Model's embedding: refused.
    with pytest.raises(ValueError, match="cannot be paired"):
        m.covis_pair(m.embed(p0, stride=16), e1)
    m2 = samatcher.Model(str(path), device="cpu")
    with pytest.raises(ValueError, match="another Model"):
        m2.covis_pair(e0, e1)
    with pytest.raises(TypeError):
        m.covis_pair(e0, "e1")


def test_precision(golden, cli, gpu_ok, tmp_path):
    """precision="f16" on a GPU: within the issue's 1e-2 of the official fp32 golden and the
    same bits as `samatcher forward --precision f16`; the CPU backend and unknown strings
    refuse it."""
    path, t = golden
    img0, img1 = array(t["input.img0"]), array(t["input.img1"])
    m = samatcher.Model(path, device="cpu", precision="f32")
    assert m.precision == "f32"
    with pytest.raises(ValueError, match="CPU reference runs f32"):
        samatcher.Model(path, device="cpu", precision="f16")
    with pytest.raises(ValueError, match="f8"):
        samatcher.Model(path, device="cpu", precision="f8")
    with pytest.raises(TypeError):
        samatcher.Model(path, device="cpu", precision=16)
    # bf16: the CPU backend's (also what device="auto" picks for it); refused on the GPU path.
    with pytest.raises(ValueError, match="bf16 runs on the CPU backend only"):
        samatcher.Model(path, device="gpu", precision="bf16")
    for dev in ("cpu", "auto"):
        mb = samatcher.Model(path, device=dev, precision="bf16")
        assert mb.precision == "bf16"
    out = mb.forward(img0, img1)
    exact = m.forward(img0, img1)
    assert not np.array_equal(out["masks"], exact["masks"])
    e = max_rel(out["masks"], array(t["output.masks"]))
    assert e <= 2.7e-2, e
    if not gpu_ok:
        return
    m = samatcher.Model(path, device="gpu", precision="f16")
    assert m.precision == "f16"
    out = m.forward(img0, img1)
    for k in ("masks", "boxes0", "boxes1"):
        e = max_rel(out[k], array(t[f"output.{k}"]))
        print(f"gpu f16: {k} vs golden max rel {e:.2e} (bound 1e-2)")
        assert e <= 1e-2, (k, e)
    out_st = tmp_path / "out-f16.safetensors"
    run_cli(cli, "forward", "--model", path, "--inputs", path, "-o", out_st, "--gpu", "--precision", "f16")
    c, _ = read_safetensors(out_st)
    for k in ("masks", "boxes0", "boxes1"):
        assert np.array_equal(array(c[f"output.{k}"]), out[k]), k


def test_bad_inputs_raise(golden, tmp_path):
    path, t = golden
    m = samatcher.Model(path, device="cpu")
    s = m.image_size
    ok = np.zeros((1, 3, s, s), np.float32)
    with pytest.raises(ValueError, match="expected .B, 3"):
        m.forward(np.zeros((1, 3, s + 1, s), np.float32), np.zeros((1, 3, s + 1, s), np.float32))
    with pytest.raises(ValueError, match="float32"):
        m.forward(ok.astype(np.float64), ok)
    with pytest.raises(ValueError, match="shape"):
        m.forward(np.zeros((s, s), np.float32), ok)
    with pytest.raises(ValueError, match="same shape"):
        m.forward(np.zeros((2, 3, s, s), np.float32), ok)
    nan = ok.copy()
    nan[0, 1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="input.img0"):
        m.forward(nan, ok)
    img = np.zeros((10, 20, 3), np.uint8)
    with pytest.raises(ValueError, match="H, W, 3"):
        m.covis(np.zeros((10, 20, 4), np.uint8), img)
    with pytest.raises(ValueError, match="uint8"):
        m.covis(img.astype(np.float32), img)
    with pytest.raises(ValueError, match="stride"):
        m.covis(img, img, stride=3)
    with pytest.raises(ValueError, match="0×"):
        m.covis(np.zeros((0, 20, 3), np.uint8), img)
    with pytest.raises(TypeError):
        m.covis(IMAGES / "slambook_1.png", img)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        m.covis(tmp_path / "nope.png", IMAGES / "slambook_1.png")
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        samatcher.Model(tmp_path / "missing.safetensors", device="cpu")
    with pytest.raises(ValueError, match="auto"):
        samatcher.Model(path, device="cuda")
    with pytest.raises(ValueError, match="config"):
        samatcher.Model(path, config="{ not json", device="cpu")
    with pytest.raises(ValueError, match="not a valid safetensors"):
        samatcher.Model(IMAGES / "slambook_1.png", device="cpu")
    with pytest.raises(ValueError, match="dtype"):
        samatcher.convert(tmp_path / "a", tmp_path / "b", tmp_path / "c", dtype="int8")
    # The model still works after all of that.
    assert m.forward(ok, ok)["masks"].shape == (1, 2, s // 4, s // 4)


def test_huge_inputs_raise_and_the_process_survives(golden):
    """A batch or an image beyond the pixel limit (the image decoder's, named in the message)
    is a ValueError before anything is allocated: the buffers passed are empty, the copies the
    sizes ask for would not fit in memory (an abort of the interpreter before the limits)."""
    path, t = golden
    m = samatcher.Model(path, device="cpu")
    s = m.image_size
    for b in (10**6, 2**40):
        with pytest.raises(ValueError, match=r"limit of \d+ pixels of 3 channels per view") as e:
            m._m.forward(b"", b"", [b, 3, s, s], [b, 3, s, s])
        assert re.search(rf"at most \d+ pairs of {s}×{s} per call", str(e.value)), e.value
    with pytest.raises(ValueError, match="overflows"):
        m._m.forward(b"", b"", [2**62, 3, s, s], [1, 3, s, s])
    for w, h in ((100_000, 100_000), (2**32 - 1, 2**32 - 1)):
        with pytest.raises(ValueError, match=rf"image 0 is {w}×{h} = \d+ pixels, more than the limit"):
            m._m.covis_rgb8(b"", w, h, b"", 4, 4, False, 1)
        with pytest.raises(ValueError, match=rf"image 1 is {w}×{h}"):
            m._m.covis_rgb8(bytes(48), 4, 4, b"", w, h, False, 1)
    with pytest.raises(ValueError, match="48 bytes for 5×4×3"):
        m._m.covis_rgb8(bytes(48), 5, 4, bytes(48), 4, 4, False, 1)
    # A batch of two pairs within the limit still runs; the model works after all of that.
    img0, img1 = array(t["input.img0"]), array(t["input.img1"])
    out = m.forward(np.concatenate([img0, img1]), np.concatenate([img1, img0]))
    assert out["masks"].shape == (2, 2, s // 4, s // 4) and out["boxes1"].shape == (2, 4)
    assert m.forward(img0, img1)["masks"].shape == (1, 2, s // 4, s // 4)


NO_MEMORY_CHILD = r"""
import re, resource, sys
import numpy as np
import samatcher

m = samatcher.Model(sys.argv[1], device="cpu")
s = m.image_size
try:
    m._m.covis_rgb8(b"", 2**20, 2**20, b"", 4, 4, False, 1)
except ValueError as e:
    limit = int(re.search(r"limit of (\d+) pixels", str(e)).group(1))
w = 10_000
h = limit // w
batch = limit // (s * s)
rgb = bytes(w * h * 3)  # calloc'd: zero pages, never touched
floats = bytes(batch * 3 * s * s * 4)
soft, hard = resource.getrlimit(resource.RLIMIT_AS)
vm = int([l for l in open("/proc/self/status") if l.startswith("VmSize:")][0].split()[1]) * 1024
resource.setrlimit(resource.RLIMIT_AS, (vm + (16 << 20), hard))
got = []
for f in (lambda: m._m.covis_rgb8(rgb, w, h, rgb, w, h, False, 1),
          lambda: m._m.forward(floats, floats, [batch, 3, s, s], [batch, 3, s, s])):
    try:
        f()
        got.append("no error")
    except MemoryError as e:
        got.append("MemoryError: " + str(e))
resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
for g in got:
    print(g)
r = m.covis(np.zeros((10, 20, 3), np.uint8), np.zeros((10, 20, 3), np.uint8))
print("alive", r.mask0.shape)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS and /proc: Linux")
def test_a_copy_that_does_not_fit_is_memory_error(golden):
    """Copies of a caller's buffer within the limits are allocated fallibly: with the address
    space capped 16 MiB above what the process uses, an RGB8 image and a batch at the limit are
    MemoryError (not an abort), and the model works once memory is back."""
    path, _ = golden
    r = subprocess.run([sys.executable, "-c", NO_MEMORY_CHILD, str(path)], capture_output=True, text=True)
    assert r.returncode == 0, f"{r.returncode}\n{r.stdout}\n{r.stderr}"
    lines = r.stdout.splitlines()
    assert lines[0].startswith("MemoryError: image 0: cannot allocate"), r.stdout
    assert lines[1].startswith("MemoryError: img0: cannot allocate"), r.stdout
    assert lines[2] == "alive (10, 20)", r.stdout


def test_threads_share_a_model_and_the_gil_is_released(golden):
    path, _ = golden
    m = samatcher.Model(path, device="cpu")
    s = m.image_size
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    imgs = [rng.random((1, 3, s, s), dtype=np.float32) for _ in range(4)]
    serial = [m.forward(x, x[:, ::-1])["masks"] for x in imgs]
    got = [None] * 4

    def work(i):
        got[i] = m.forward(imgs[i], imgs[i][:, ::-1])["masks"]

    ts = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for i in range(4):
        assert np.array_equal(got[i], serial[i]), i
    # While a forward runs in another thread, this thread keeps running Python code.
    t = threading.Thread(target=work, args=(0,))
    spins, t0 = 0, time.perf_counter()
    t.start()
    while t.is_alive():
        spins += 1
    dt = time.perf_counter() - t0
    print(f"{spins} loop iterations during a {dt * 1e3:.0f} ms forward")
    assert spins > 1000, "the GIL was held during the forward"


def test_adapters_and_convert(tmp_path, golden):
    ads = samatcher.adapters()
    assert isinstance(ads, list)
    for a in ads:
        assert {"index", "name", "backend", "device_type"} <= set(a)
    out = tmp_path / "converted.safetensors"
    rep = samatcher.convert(
        GOLDEN / "tiny_seed7_sam2.pt", GOLDEN / "tiny_seed7_samatcher_msd.ckpt", out,
        config=ROOT / "configs" / "tiny.json",
    )
    assert isinstance(rep, str) and rep
    # The converted model is the golden one: the same outputs.
    _, t = golden
    o = samatcher.Model(out, device="cpu").forward(array(t["input.img0"]), array(t["input.img1"]))
    assert max_rel(o["masks"], array(t["output.masks"])) <= TOL
    with pytest.raises(FileNotFoundError):
        samatcher.convert(tmp_path / "no.pt", GOLDEN / "tiny_seed7_samatcher_msd.ckpt", tmp_path / "x")


def test_thread_variable_is_parsed_and_bounded(golden):
    """SAMATCHER_THREADS is read by the Python package's CPU backend with the CLI's parser (a
    fresh interpreter each: the thread pool is sized once per process)."""
    path, _ = golden
    code = "import sys, samatcher; samatcher.Model(sys.argv[1], device='cpu'); print('ok')"
    env = dict(os.environ)
    for bad in ("many", "0", "100000"):
        env["SAMATCHER_THREADS"] = bad
        r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env)
        assert r.returncode != 0 and "SAMATCHER_THREADS" in r.stderr and "ValueError" in r.stderr, (bad, r.stderr)
    env["SAMATCHER_THREADS"] = "1"
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
