"""samatcher: the SAMatcher co-visibility model in-process (WGSL on wgpu, or the CPU reference
backend), with no PyTorch and no CUDA.

    import samatcher
    m = samatcher.Model("model.safetensors", device="auto")
    r = m.covis("a.jpg", "b.jpg")            # paths or (H, W, 3) uint8 arrays
    print(r.box0, r.box1, r.mask0.shape)     # boxes (x1, y1, x2, y2), uint8 masks at original size
    out = m.forward(img0, img1)              # raw model: (B,3,S,S) float32 -> masks, boxes0, boxes1
    e0, e1 = m.embed("a.jpg"), m.embed("b.jpg")  # each image's trunk once (a collection) ...
    r = m.covis_pair(e0, e1)                 # ... then every pair at a few percent of the cost

Errors: ValueError (bad input: shapes, dtypes, NaN, a bad config, model file or device string),
FileNotFoundError (a missing file), RuntimeError (anything else), with the engine's message.
A Model may be shared by threads: its calls are serialised inside and release the GIL.
"""

import json
import os
import warnings

import numpy as np

from . import _native

__version__ = _native.__version__
__all__ = ["Model", "CovisResult", "Embedding", "adapters", "convert", "__version__"]


def _pathlike(x):
    return isinstance(x, (str, bytes, os.PathLike))


def _floats(x, name):
    a = np.asarray(x)
    if a.dtype != np.float32:
        raise ValueError(f"{name}: dtype {a.dtype}, expected float32 (preprocessed images)")
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4:
        raise ValueError(f"{name}: shape {a.shape}, expected (B, 3, S, S) or (3, S, S)")
    return np.ascontiguousarray(a)


def _rgb8(x, name):
    a = np.asarray(x)
    if a.dtype != np.uint8:
        raise ValueError(f"{name}: dtype {a.dtype}, expected uint8 (H, W, 3)")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name}: shape {a.shape}, expected (H, W, 3)")
    return np.ascontiguousarray(a)


class CovisResult:
    """The co-visible regions of one image pair.

    mask0, mask1: uint8 (H, W) soft masks at each image's original size (round(P * 255)),
    byte for byte the mask0.png / mask1.png of `samatcher covis`.
    box0, box1: the model boxes in original pixels, (x1, y1, x2, y2) float32 (result.json
    bbox0 / bbox1, what dloc's overlap estimator returns).
    refined_box0, refined_box1: model box ∩ tight box of {P > 0.3} (refined_bbox0 / 1).
    box_input0, box_input1: the model boxes in model-input pixels.
    scores: (view 0, view 1) dicts with iou_pred (4), mask_token, iou_selected, stability,
    object_score (None without the head).
    degenerate, degenerate_reason: the degenerate-region test (a guided matcher falls back to
    the full images).
    timings: per-stage milliseconds (decode_ms, preprocess_ms, upload_ms, forward_ms,
    postprocess_ms, total_ms).
    """

    __slots__ = (
        "mask0", "mask1", "box0", "box1", "refined_box0", "refined_box1", "box_input0",
        "box_input1", "scores", "degenerate", "degenerate_reason", "timings",
    )

    def __init__(self, d):
        for v in (0, 1):
            w, h = d[f"size{v}"]
            mask = np.frombuffer(d[f"mask{v}"], dtype=np.uint8).reshape(h, w)
            setattr(self, f"mask{v}", mask)
            for k in ("box", "refined_box", "box_input"):
                setattr(self, f"{k}{v}", np.asarray(d[f"{k}{v}"], dtype=np.float32))
        self.scores = (d["scores0"], d["scores1"])
        self.degenerate = bool(d["degenerate"])
        self.degenerate_reason = d["degenerate_reason"]
        self.timings = d["timings"]

    def __repr__(self):
        b = lambda x: "[" + ", ".join(f"{v:.1f}" for v in x) + "]"
        return (f"CovisResult(box0={b(self.box0)}, box1={b(self.box1)}, "
                f"mask0={self.mask0.shape}, mask1={self.mask1.shape}, "
                f"degenerate={self.degenerate})")


def _stride(stride):
    if not isinstance(stride, int) or isinstance(stride, bool):
        raise TypeError(f"stride: expected an int, got {type(stride).__name__}")
    if stride < 0:
        raise ValueError(f"stride {stride}: expected 1, 8 or 16")
    return stride


class Embedding:
    """An image's pair-independent features (trunk + neck: ~95 % of a pair's work), made once
    by Model.embed and paired many times by Model.covis_pair. Opaque; holds the model's device
    memory while alive. It pairs only with embeddings of the same model made with the same
    bgr / stride (ValueError otherwise).

    key: what it was made with (dict: model and config SHA-256, preprocessing, precision,
    engine version, the image's content SHA-256). nbytes: the bytes its tensors hold.
    """

    __slots__ = ("_e", "_model")

    def __init__(self, native, model):
        self._e = native
        self._model = model

    @property
    def key(self):
        return json.loads(self._e.key_json)

    @property
    def nbytes(self):
        return self._e.nbytes

    def save(self, path):
        """Writes it as a safetensors file (atomically): the format of `samatcher embed`'s
        cache entries."""
        self._model._m.save_embedding(self._e, os.fsdecode(path))

    @classmethod
    def load(cls, model, path):
        """Reads an embedding file made by `model` (same model and config, precision and engine
        version; ValueError naming what differs otherwise)."""
        return cls(model._m.load_embedding(os.fsdecode(path)), model)

    def __repr__(self):
        k = self.key
        return f"samatcher.Embedding(image={k['image_sha256'][:12]}, nbytes={self.nbytes})"


class Model:
    """A SAMatcher model loaded on one device.

    path: the model file (safetensors, as `samatcher convert` writes it).
    config: None (the file's metadata, else the shipped config its weight shapes fit exactly, else
    the official one), a dict, JSON text, or the path
    of a JSON file.
    device: "auto" (a real GPU adapter, else the CPU backend; a CPU adapter such as
    lavapipe only when named), "gpu" (the best adapter of any kind), "gpu:INDEX",
    "gpu:NAME" (see adapters()) or "cpu".
    precision: None (the SAMATCHER_PRECISION variable, else "f32"), "f32" (exact official
    parity), "f16" (linear and conv weights stored as f16 on the GPU, f32 accumulation; needs
    an adapter with SHADER_F16, RuntimeError otherwise; ValueError on the CPU backend) or
    "bf16" (the CPU backend's: the trunk and neck's products on bf16 operands with f32
    accumulation, half their weight memory; ValueError on a GPU device).
    """

    def __init__(self, path, config=None, device="auto", precision=None):
        if not _pathlike(path):
            raise TypeError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
        if not isinstance(device, str):
            raise TypeError(f"device: expected a str, got {type(device).__name__}")
        if precision is not None and not isinstance(precision, str):
            raise TypeError(f"precision: expected None or a str, got {type(precision).__name__}")
        cj = cp = None
        if isinstance(config, dict):
            cj = json.dumps(config)
        elif isinstance(config, str) and config.lstrip().startswith("{"):
            cj = config
        elif _pathlike(config):
            cp = os.fsdecode(config)
        elif config is not None:
            raise TypeError(f"config: expected None, a dict, JSON text or a path, got {type(config).__name__}")
        self._m = _native.Model(os.fsdecode(path), cj, cp, device, precision)

    @property
    def backend(self):
        """"gpu" or "cpu"."""
        return self._m.backend

    @property
    def precision(self):
        """"f32", "f16" or "bf16": the precision the model runs in."""
        return self._m.precision

    @property
    def adapter(self):
        """The adapter's (or the CPU backend's) name."""
        return self._m.adapter

    @property
    def image_size(self):
        """The model input size S."""
        return self._m.image_size

    @property
    def info(self):
        """The model's label, SHA-256, image size and width (dict)."""
        return json.loads(self._m.info_json)

    def forward(self, img0, img1):
        """The raw model, exactly what `samatcher forward` writes.

        img0, img1: preprocessed float32 arrays (B, 3, S, S) or (3, S, S), contiguous or not,
        prepared as covis prepares a photo: the long side resized to S (the other to
        round(side*S/long), half to even, then up to the stride), bilinear as OpenCV's
        INTER_LINEAR, placed top left and zero-padded to S x S, RGB planar, values = 8-bit
        pixel / 255 in [0, 1], no mean/std normalisation.
        Returns {"masks": (B, 2, S/4, S/4) logits, "boxes0": (B, 4), "boxes1": (B, 4)},
        float32 numpy arrays (boxes (x1, y1, x2, y2) in input pixels).
        """
        a, b = _floats(img0, "img0"), _floats(img1, "img1")
        m, ms, b0, b1, bs, self._engine_ms = self._m.forward(
            a.tobytes(), b.tobytes(), list(a.shape), list(b.shape)
        )
        f = lambda buf, shape: np.frombuffer(buf, dtype="<f4").reshape(shape)
        return {"masks": f(m, ms), "boxes0": f(b0, bs), "boxes1": f(b1, bs)}

    def covis(self, img0, img1, bgr=False, stride=1):
        """The image pipeline of `samatcher covis`: dloc preprocessing, the forward, masks at
        original resolution, model and refined boxes, scores.

        img0, img1: image paths (decoded by the engine: EXIF orientation applied) or (H, W, 3)
        uint8 RGB arrays. bgr: feed the model BGR (the official DISK / LoFTR pipelines do).
        stride: input alignment 1, 8 (LoFTR) or 16 (DISK). Returns a CovisResult.
        """
        stride = _stride(stride)
        if _pathlike(img0) and _pathlike(img1):
            d = self._m.covis_paths(os.fsdecode(img0), os.fsdecode(img1), bool(bgr), stride)
        elif _pathlike(img0) or _pathlike(img1):
            raise TypeError("img0 and img1 must both be paths or both be arrays")
        else:
            a, b = _rgb8(img0, "img0"), _rgb8(img1, "img1")
            d = self._m.covis_rgb8(
                a.tobytes(), a.shape[1], a.shape[0],
                b.tobytes(), b.shape[1], b.shape[0], bool(bgr), stride,
            )
        return CovisResult(d)

    def embed(self, image, bgr=False, stride=1):
        """The embedding of one image (a path, decoded by the engine and keyed by the file's
        content hash, or an (H, W, 3) uint8 RGB array): its trunk + neck, computed once. Pair
        embeddings with covis_pair; bgr and stride as for covis (they are part of the key)."""
        stride = _stride(stride)
        if _pathlike(image):
            e = self._m.embed_path(os.fsdecode(image), bool(bgr), stride)
        else:
            a = _rgb8(image, "image")
            e = self._m.embed_rgb8(a.tobytes(), a.shape[1], a.shape[0], bool(bgr), stride)
        return Embedding(e, self)

    def covis_pair(self, e0, e1, bgr=False, stride=1):
        """The pair step on two embeddings of this model (fuser + decoder + post-processing):
        the CovisResult covis gives for the two images, at a few percent of its cost."""
        for n, e in (("e0", e0), ("e1", e1)):
            if not isinstance(e, Embedding):
                raise TypeError(f"{n}: expected a samatcher.Embedding, got {type(e).__name__}")
            if e._model is not self:
                raise ValueError(f"{n}: an embedding of another Model object: embed with this one")
        return CovisResult(self._m.covis_embedded(e0._e, e1._e, bool(bgr), _stride(stride)))

    def load_embedding(self, path):
        """Embedding.load(self, path)."""
        return Embedding.load(self, path)

    def __repr__(self):
        return f"samatcher.Model(image_size={self.image_size}, backend={self.backend!r}, adapter={self.adapter!r})"


def adapters():
    """The GPU adapters that enumerate: a list of dicts {index, name, backend, device_type,
    driver}; select one with device="gpu:INDEX" or "gpu:NAME"."""
    return json.loads(_native.adapters_json())


def convert(sam2, samatcher_ckpt, out, dtype="f32", config=None, keep_all=False):
    """Converts the official checkpoints (SAM 2.1-HQ .pt + SAMatcher .ckpt) into one safetensors
    model file, as `samatcher convert` does (no PyTorch needed). dtype: "f32" or "f16".
    Returns the converter's report (str); its warnings are issued as Python warnings."""
    report, warns = _native.convert(
        os.fsdecode(sam2), os.fsdecode(samatcher_ckpt), os.fsdecode(out), dtype,
        None if config is None else os.fsdecode(config), bool(keep_all),
    )
    for w in warns:
        warnings.warn(w, RuntimeWarning, stacklevel=2)
    return report
