"""The Python layer's cost on a forward: wall time of `Model.forward` (numpy in, numpy out)
against the engine's own forward inside it (Session::forward: upload, model, download), median
over repeated calls after a warm-up.

    python python/benches/overhead.py MODEL.safetensors [--device cpu] [--iters 30]
"""

import argparse
import statistics
import time

import numpy as np

import samatcher


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--iters", type=int, default=30)
    a = ap.parse_args()
    m = samatcher.Model(a.model, device=a.device)
    s = m.image_size
    rng = np.random.default_rng(0)
    x0 = rng.random((1, 3, s, s), dtype=np.float32)
    x1 = rng.random((1, 3, s, s), dtype=np.float32)
    for _ in range(3):
        m.forward(x0, x1)
    outer, inner = [], []
    for _ in range(a.iters):
        t = time.perf_counter()
        m.forward(x0, x1)
        outer.append((time.perf_counter() - t) * 1e3)
        inner.append(m._engine_ms)
    mo, mi = statistics.median(outer), statistics.median(inner)
    d = statistics.median(o - i for o, i in zip(outer, inner))
    print(f"{m.adapter} ({m.backend}), image {s}, {a.iters} calls: Model.forward median {mo:.2f} ms, "
          f"engine forward median {mi:.2f} ms, Python layer median {d:.3f} ms = {100 * d / mi:.2f} %")


if __name__ == "__main__":
    main()
