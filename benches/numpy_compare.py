#!/usr/bin/env python3
"""Per-pixel, per-situation golden comparison in NumPy: the peer baseline of
`abtf-inspect bench` (issue 8).

This is the comparison a user would write themselves once the sample is
registered to the golden model: for every lighting situation and pixel the
z-score (sample / gain - golden mean) / golden spread, the largest |z| over
the channels, then aggregates per situation (largest and mean |z|, pixels
scored) and per pixel (largest |z| over the situations, number of situations
with |z| above the low threshold).

It applies the same rules as `abtf-inspect compare` (inspect::deviation), so
the results can be checked against it:

- a pixel with a non-finite sample value is not scored (the bench exports
  pixels outside the sample, within the edge margin, or that the warp could
  not sample as NaN);
- a channel whose golden mean is NaN, saturated (>= `saturated`), dark
  (< `dark`), or whose spread is not > 0, is not scored;
- a saturated sample channel that does not read brighter than the golden is
  not scored (a clipped reading only bounds the value from below);
- a situation whose gain was implausible (exported inverse gain NaN) is not
  scored.

numpy only. Usage:

    numpy_compare.py DIR [--repeat N] [--chunk S]

DIR holds what `abtf-inspect bench` exported: sample.npy (S, H, W, C) f32,
the registered sample, un-normalized; inv_gain.npy (S,) f32; mean.npy and
spread.npy (S, H, W, C) f32, the golden model; meta.json (limits). Writes
DIR/numpy_result.json (timings, per-situation aggregates), DIR/maxabs.f32
(H*W little-endian f32) and DIR/over_low.u32 (H*W little-endian u32).
"""

import argparse
import json
import os
import sys
import time

import numpy as np


def load(d):
    """The exported arrays, memory-mapped, and the limits."""
    with open(os.path.join(d, "meta.json"), encoding="utf-8") as f:
        meta = json.load(f)
    arrays = {
        name: np.load(os.path.join(d, name + ".npy"), mmap_mode="r")
        for name in ("sample", "inv_gain", "mean", "spread")
    }
    return arrays, meta


def compare(sample, inv_gain, mean, spread, sat, dark, low, chunk):
    """Scores of every (situation, pixel); aggregates per situation and pixel."""
    n_sit, h, w, _ = sample.shape
    sat = np.float32(sat)
    dark = np.float32(dark)
    low = np.float32(low)
    maxabs = np.zeros((h, w), np.float32)
    over_low = np.zeros((h, w), np.uint32)
    sit_max = np.zeros(n_sit, np.float32)
    sit_sum = np.zeros(n_sit, np.float64)
    sit_scored = np.zeros(n_sit, np.int64)
    for start in range(0, n_sit, chunk):
        stop = min(start + chunk, n_sit)
        g = np.asarray(inv_gain[start:stop], np.float32)
        keep = np.isfinite(g)
        if not keep.any():
            continue
        idx = np.nonzero(keep)[0]
        s = np.asarray(sample[start:stop])[idx]
        m = np.asarray(mean[start:stop])[idx]
        sd = np.asarray(spread[start:stop])[idx]
        gk = g[idx][:, None, None, None]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            z = (s * gk - m) / sd
        finite_px = np.isfinite(s).all(axis=3)
        ok = (m < sat) & (m >= dark) & (sd > 0)
        ok &= ~((s >= sat) & (z <= 0))
        absz = np.where(ok, np.abs(z), np.float32(-1.0))
        best = absz.max(axis=3)  # largest |z| over the channels
        scored = finite_px & (best >= 0)
        a = np.where(scored, best, np.float32(0.0))
        maxabs = np.maximum(maxabs, a.max(axis=0))
        over_low += (scored & (a > low)).sum(axis=0, dtype=np.uint32)
        k = start + idx
        sit_max[k] = a.reshape(len(idx), -1).max(axis=1)
        sit_sum[k] = a.reshape(len(idx), -1).sum(axis=1, dtype=np.float64)
        sit_scored[k] = scored.reshape(len(idx), -1).sum(axis=1)
    return maxabs, over_low, sit_max, sit_sum, sit_scored


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--chunk", type=int, default=16, help="situations per vectorized step")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    arrays, meta = load(args.dir)
    # Copy the arrays into memory, so that the timed runs measure the
    # comparison, not page faults (a user's arrays would already be loaded).
    arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}
    load_s = time.perf_counter() - t0
    times = []
    result = None
    for _ in range(max(1, args.repeat)):
        t = time.perf_counter()
        result = compare(
            arrays["sample"],
            arrays["inv_gain"],
            arrays["mean"],
            arrays["spread"],
            meta["saturated"],
            meta["dark"],
            meta["threshold_low"],
            max(1, args.chunk),
        )
        times.append(time.perf_counter() - t)
    maxabs, over_low, sit_max, sit_sum, sit_scored = result
    maxabs.astype("<f4").tofile(os.path.join(args.dir, "maxabs.f32"))
    over_low.astype("<u4").tofile(os.path.join(args.dir, "over_low.u32"))
    out = {
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "shape": list(arrays["sample"].shape),
        "load_s": load_s,
        "compute_s": times,
        "situation_max": [float(v) for v in sit_max],
        "situation_sum": [float(v) for v in sit_sum],
        "situation_scored": [int(v) for v in sit_scored],
        "over_low_total": int(over_low.sum(dtype=np.uint64)),
    }
    with open(os.path.join(args.dir, "numpy_result.json"), "w", encoding="utf-8") as f:
        json.dump(out, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
