"""SAMatcher as the overlap estimator of a dloc/hloc-style matching pipeline, in-process.

dloc runs an overlap stage before matching: for every pair of the pair file an overlap model
(OETR, SAMatcher, ...) takes the two images and returns one box per view (plus, for SAMatcher,
the co-visibility masks); the matcher then works on the crops. This is that stage, with the
same shape as dloc's SAMatcher overlap wrapper (two images in, two boxes + masks out), and the
loop that writes the results for the matching stage:

    python python/examples/dloc_overlap.py MODEL.safetensors PAIRS.txt IMAGE_ROOT OUT.json [--device cpu]

Each pair's entry: bbox0/bbox1 (model boxes, original pixels, x1 y1 x2 y2: what dloc crops to),
refined boxes, predicted IoU, the degenerate flag (a matcher falls back to the full images),
the co-visible fraction of each mask, and the crop sizes the matcher would receive.
"""

import argparse
import json
import sys
import time

import numpy as np

import samatcher


class SAMatcherOverlap:
    """dloc-style overlap model: `model({"image0": ..., "image1": ...})` with paths or (H,W,3)
    uint8 arrays; returns {"bbox0", "bbox1", "mask0", "mask1", ...} as numpy arrays."""

    default_conf = {"device": "auto", "bgr": False, "stride": 1}

    def __init__(self, weights, conf=None):
        self.conf = {**self.default_conf, **(conf or {})}
        self.model = samatcher.Model(weights, device=self.conf["device"])

    def __call__(self, data):
        r = self.model.covis(data["image0"], data["image1"], bgr=self.conf["bgr"], stride=self.conf["stride"])
        return {
            "bbox0": r.box0, "bbox1": r.box1,
            "refined_bbox0": r.refined_box0, "refined_bbox1": r.refined_box1,
            "mask0": r.mask0, "mask1": r.mask1,
            "iou0": r.scores[0]["iou_selected"], "iou1": r.scores[1]["iou_selected"],
            "degenerate": r.degenerate, "time_ms": r.timings["total_ms"],
        }


def crop_size(box, mask):
    h, w = mask.shape
    x1, y1, x2, y2 = (float(v) for v in box)
    x1, x2 = max(0.0, min(x1, x2)), min(float(w), max(x1, x2))
    y1, y2 = max(0.0, min(y1, y2)), min(float(h), max(y1, y2))
    return [int(round(x2 - x1)), int(round(y2 - y1))]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("pairs", help="pair file: the first two tokens of a line are image paths")
    ap.add_argument("images", help="root of the pair file's image paths")
    ap.add_argument("out", help="output JSON")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--bgr", action="store_true")
    ap.add_argument("--stride", type=int, default=1)
    a = ap.parse_args(argv)
    overlap = SAMatcherOverlap(a.model, {"device": a.device, "bgr": a.bgr, "stride": a.stride})
    print(f"overlap model on {overlap.model.adapter} ({overlap.model.backend})")
    results, t0 = {}, time.perf_counter()
    with open(a.pairs) as f:
        pairs = [l.split()[:2] for l in f if l.strip() and not l.startswith("#")]
    for n0, n1 in pairs:
        p = overlap({"image0": f"{a.images}/{n0}", "image1": f"{a.images}/{n1}"})
        key = f"{n0} {n1}"
        results[key] = {
            "bbox0": p["bbox0"].tolist(), "bbox1": p["bbox1"].tolist(),
            "refined_bbox0": p["refined_bbox0"].tolist(), "refined_bbox1": p["refined_bbox1"].tolist(),
            "iou": [p["iou0"], p["iou1"]], "degenerate": p["degenerate"],
            "covisible_fraction": [float(np.mean(p["mask0"] > 127)), float(np.mean(p["mask1"] > 127))],
            "crop_size": [crop_size(p["bbox0"], p["mask0"]), crop_size(p["bbox1"], p["mask1"])],
        }
        b = lambda x: "[" + ", ".join(f"{v:.1f}" for v in x) + "]"
        print(f"{key}: bbox0 {b(p['bbox0'])} bbox1 {b(p['bbox1'])} degenerate {p['degenerate']} ({p['time_ms']:.0f} ms)")
    with open(a.out, "w") as f:
        json.dump(results, f, indent=1)
    print(f"{len(results)} pairs in {time.perf_counter() - t0:.1f} s -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
