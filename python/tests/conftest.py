"""Fixtures of the Python package tests: the repository's test data (the golden model merged
from its stored halves, read with a minimal safetensors reader), a tiny PNG decoder for the
bundled frames (no imaging package needed), and the `samatcher` command line (the reference
the package must equal)."""

import json
import os
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden"
IMAGES = ROOT / "examples" / "images"
DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64, "BF16": np.uint16}


def read_safetensors(path):
    """{name: (dtype, shape, raw bytes)}, metadata."""
    b = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", b[:8])
    head = json.loads(b[8 : 8 + n])
    meta = head.pop("__metadata__", {}) or {}
    base = 8 + n
    out = {}
    for k, v in head.items():
        s, e = v["data_offsets"]
        out[k] = (v["dtype"], v["shape"], b[base + s : base + e])
    return out, meta


def write_safetensors(path, tensors, meta):
    head, off, blobs = {}, 0, []
    for k in sorted(tensors):
        dt, shape, raw = tensors[k]
        head[k] = {"dtype": dt, "shape": shape, "data_offsets": [off, off + len(raw)]}
        off += len(raw)
        blobs.append(raw)
    if meta:
        head["__metadata__"] = meta
    h = json.dumps(head, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def array(t):
    dt, shape, raw = t
    return np.frombuffer(raw, dtype=DTYPES[dt]).reshape(shape)


@pytest.fixture(scope="session")
def golden(tmp_path_factory):
    """(model path, tensors): the flash golden file (weights, inputs, official outputs)."""
    common, _ = read_safetensors(GOLDEN / "tiny_seed7_common.safetensors")
    own, meta = read_safetensors(GOLDEN / "tiny_flash_seed7.safetensors")
    assert not set(common) & set(own)
    merged = {**common, **own}
    p = tmp_path_factory.mktemp("golden") / "tiny_flash_seed7.safetensors"
    write_safetensors(p, merged, meta)
    return p, merged


def decode_png(path):
    """8-bit grey or RGB, non-interlaced PNG (the bundled frames, covis masks) -> (H, W, 3) or
    (H, W) uint8."""
    b = Path(path).read_bytes()
    assert b[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, w = 8, b"", None
    while pos < len(b):
        (n,) = struct.unpack(">I", b[pos : pos + 4])
        kind, data = b[pos + 4 : pos + 8], b[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            w, h, depth, color, _, _, inter = struct.unpack(">IIBBBBB", data)
            assert depth == 8 and color in (0, 2) and inter == 0, "only 8-bit grey/RGB non-interlaced"
            ch = 3 if color == 2 else 1
        elif kind == b"IDAT":
            idat += data
    raw = zlib.decompress(idat)
    stride, bpp = w * ch, ch
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw, dtype=np.uint8, count=stride, offset=y * (stride + 1) + 1).astype(np.int32)
        cur = np.zeros(stride, dtype=np.int32)
        for x in range(stride):
            a = cur[x - bpp] if x >= bpp else 0
            c = prev[x - bpp] if x >= bpp else 0
            up = prev[x]
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = up
            elif f == 3:
                p = (a + up) >> 1
            else:
                pa, pb, pc = abs(up - c), abs(a - c), abs(a + up - 2 * c)
                p = a if pa <= pb and pa <= pc else (up if pb <= pc else c)
            cur[x] = (line[x] + p) & 255
        out[y] = cur
        prev = cur
    return out.reshape(h, w, 3) if ch == 3 else out


@pytest.fixture(scope="session")
def cli():
    """The `samatcher` binary: $SAMATCHER_BIN, else target/{debug,release}/samatcher."""
    cands = [os.environ.get("SAMATCHER_BIN")] + [str(ROOT / "target" / p / "samatcher") for p in ("debug", "release")]
    for c in cands:
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    found = shutil.which("samatcher")
    if found:
        return found
    pytest.fail("the samatcher binary is missing: run `cargo build` first or set SAMATCHER_BIN")


def run_cli(cli, *args):
    r = subprocess.run([cli, *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, f"{args}: {r.stdout}\n{r.stderr}"
    return r.stdout


@pytest.fixture(scope="session")
def gpu_ok():
    """Whether a GPU adapter enumerates; under CI=true a missing one is a failure."""
    import samatcher

    ok = len(samatcher.adapters()) > 0
    if not ok and os.environ.get("CI") == "true":
        pytest.fail("no GPU adapter under CI=true")
    return ok
