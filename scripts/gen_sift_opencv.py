#!/usr/bin/env python3
"""Test-data generator (never used by the engine): OpenCV SIFT_create() defaults on slambook frames.

    python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
    /tmp/cvenv/bin/python scripts/gen_sift_opencv.py tests/data/slambook_rgbd tests/data/sift_opencv

Per frame F (grey = cv2.cvtColor(imread(F), COLOR_BGR2GRAY), BT.601, rounded to uint8):
  F.kpts.txt   one keypoint a line: x y size angle response octave (OpenCV KeyPoint fields)
  F.desc.u8    n x 128 uint8 descriptors, row-major, same order
For the pair of the first two frames: pair.txt with OpenCV BFMatcher ratio-0.8 and mutual-NN counts.
For every pair of pairs.txt: ../opencv_matches/<stem0>-<stem1>.json, OpenCV SIFT + BFMatcher ratio 0.8
  at original resolution in samatcher's match-file format (matched keypoints only).
With --time (nothing is written then): SIFT extraction ms and ms per megapixel on every frame, one
thread, median of 5 after one warm-up, printed; the comparison with `cargo bench --bench sift`:

    /tmp/cvenv/bin/python scripts/gen_sift_opencv.py --time tests/data/slambook_rgbd
"""
import json, sys, time, pathlib
import cv2
import numpy as np

FRAMES = ["1", "2"]


def gray(root, f):
    img = cv2.imread(str(root / "color" / f"{f}.png"), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def gray_path(root, name):
    return cv2.cvtColor(cv2.imread(str(root / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)


def time_frames(root):
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    for f in ["1", "2", "3", "4", "5"]:
        g = gray(root, f)
        sift.detectAndCompute(g, None)
        ts = []
        for _ in range(5):
            t = time.perf_counter()
            kps, _ = sift.detectAndCompute(g, None)
            ts.append(time.perf_counter() - t)
        mp = g.shape[0] * g.shape[1] / 1e6
        ms = np.median(ts) * 1e3
        print(f"frame {f}: {g.shape[1]}x{g.shape[0]} {ms:.1f} ms, {ms / mp:.1f} ms/MP, {len(kps)} kpts "
              f"(cv2 {cv2.__version__}, 1 thread)")


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    if "--time" in sys.argv:
        time_frames(pathlib.Path(args[0]))
        return
    root, out = pathlib.Path(args[0]), pathlib.Path(args[1])
    out.mkdir(parents=True, exist_ok=True)
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    feats = {}
    for f in FRAMES:
        g = gray(root, f)
        kps, desc = sift.detectAndCompute(g, None)
        feats[f] = (kps, desc)
        with open(out / f"{f}.kpts.txt", "w") as fh:
            fh.write(f"# opencv {cv2.__version__} SIFT_create() on color/{f}.png grey {g.shape[1]}x{g.shape[0]}\n")
            for k in kps:
                fh.write(f"{k.pt[0]:.4f} {k.pt[1]:.4f} {k.size:.4f} {k.angle:.4f} {k.response:.6f} {k.octave}\n")
        desc.astype(np.uint8).tofile(out / f"{f}.desc.u8")
        print(f, len(kps))
    (k0, d0), (k1, d1) = feats[FRAMES[0]], feats[FRAMES[1]]
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(d0, d1, k=2)
    ratio = sum(1 for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance)
    mutual = len(cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(d0, d1))
    with open(out / "pair.txt", "w") as fh:
        fh.write(f"# OpenCV BFMatcher on {FRAMES[0]}-{FRAMES[1]}: ratio-0.8 matches, mutual-NN matches\n")
        fh.write(f"{ratio} {mutual}\n")
    print("ratio", ratio, "mutual", mutual)
    mdir = out.parent / "opencv_matches"
    mdir.mkdir(exist_ok=True)
    for line in open(root / "pairs.txt"):
        t = line.split()
        if len(t) < 2:
            continue
        ka, da = sift.detectAndCompute(gray_path(root, t[0]), None)
        kb, db = sift.detectAndCompute(gray_path(root, t[1]), None)
        good = [m[0] for m in bf.knnMatch(da, db, k=2) if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        k0 = [[round(ka[m.queryIdx].pt[0], 3), round(ka[m.queryIdx].pt[1], 3)] for m in good]
        k1 = [[round(kb[m.trainIdx].pt[0], 3), round(kb[m.trainIdx].pt[1], 3)] for m in good]
        stem = lambda n: pathlib.Path(n).stem
        with open(mdir / f"{stem(t[0])}-{stem(t[1])}.json", "w") as fh:
            json.dump({"name": "opencv-sift-ratio0.8", "kpts0": k0, "kpts1": k1,
                       "matches": [[i, i] for i in range(len(good))]}, fh, separators=(",", ":"))


if __name__ == "__main__":
    main()
