#!/usr/bin/env python3
"""Independent DFMF decoder (bonn-btf.md sections 3-4) in numpy, used to
generate reference decodes for Meso's tests, and an optional comparison
with btf-extractor (which wraps btf.hh: rows mirrored, BGR order, model 11
with btf.hh's formula and clamping).

usage: scripts/dfmf_reference.py nodes/tests/data/formats/dfmf_rgb.btf ...
writes <name>.ref.f32: float32 little-endian, shape (pairs, H, W, 3) for the
(view, light) pairs below, in stored row order and RGB.
"""
import struct
import sys

import numpy as np

PAIRS = [(0, 0), (5, 17), (80, 80), (40, 3)]
EPS = 1e-5
YUV2RGB = np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])


def read(path):
    b = open(path, "rb").read()
    assert b.startswith(b"!DFMF08FC"), "not DFMF"
    p = 9 + (b[9:10] == b"R")
    rflag = b[9:10] == b"R"
    u32 = lambda o: struct.unpack_from("<I", b, o)[0]
    size = u32(p)
    version = u32(p + 4)
    q = p + 4 + 4 + 240 + 4 + 12
    cosine = 0
    if version > 1:
        cosine = u32(q)
        q += 4
    if version > 2:
        q += 4 + u32(q)
    nch = 3
    if version > 3:
        nch = u32(q)
        q += 4
        for _ in range(nch):
            q += 4 + u32(q)
    assert q - p == size, "meta size"
    V = u32(q)
    q += 4
    # per view: (theta, phi), its light count L, its light list (section 9: 660 bytes a view for 81 x 81)
    L = u32(q + 8)
    views = np.stack([np.frombuffer(b, "<f4", 2, q + v * (12 + 8 * L)) for v in range(V)])
    lights = np.frombuffer(b, "<f4", 2 * L, q + 12).reshape(L, 2)
    q += V * (12 + 8 * L)
    W, H = u32(q), u32(q + 4)
    q += 8
    if rflag:
        q += 4 + 36 * u32(q)
    q += 4  # K max
    model = struct.unpack_from("<i", b, q)[0]
    mean = np.frombuffer(b, "<f4", 3, q + 4).astype(np.float64)
    M = np.frombuffer(b, "<f4", 9, q + 16).astype(np.float64).reshape(3, 3)
    q += 4 + 12 + 36
    chans = []
    for _ in range(nch):
        s = b[q]
        K, rows, cols = struct.unpack_from("<III", b, q + 1)
        q += 13 + K * s
        dt = {2: "<f2", 4: "<f4", 8: "<f8"}[s]
        U = np.frombuffer(b, dt, rows * K, q).astype(np.float64).reshape(rows, K)
        q += rows * K * s
        SV = np.frombuffer(b, dt, cols * K, q).astype(np.float64).reshape(cols, K)
        q += cols * K * s
        chans.append((U, SV))
    assert q == len(b), "trailing bytes"
    return dict(V=V, L=L, W=W, H=H, model=model, mean=mean, M=M, chans=chans, cosine=cosine, lights=lights)


def decode(f, v, l):
    r = v * f["L"] + l
    d = np.stack([SV @ U[r] for U, SV in f["chans"]], axis=1)  # texels x C
    m = f["model"]
    if m == 0:
        out = d
    elif m == 1:
        out = d @ YUV2RGB.T
    elif m == 3:
        out = d @ f["M"] + f["mean"]
    elif m == 11:
        y = np.exp(d[:, 0]) - EPS
        yuv = np.stack([y, d[:, 1] * (y + EPS), d[:, 2] * (y + EPS)], axis=1)
        out = yuv @ YUV2RGB.T
    elif m == 12:
        out = np.exp(d) - EPS
    else:
        raise SystemExit(f"model {m} not in this reference")
    if f["cosine"]:
        out = out / np.cos(f["lights"][l, 0])
    return out.reshape(f["H"], f["W"], -1)


def main():
    for path in sys.argv[1:]:
        f = read(path)
        ref = np.stack([decode(f, v, l) for v, l in PAIRS]).astype("<f4")
        out = path[: -len(".btf")] + ".ref.f32"
        ref.tofile(out)
        print(f"{path}: model {f['model']}, {f['W']}x{f['H']}, V={f['V']} L={f['L']}, wrote {out} {ref.shape}")
        try:
            import btf_extractor
        except ImportError:
            print("  btf-extractor not installed; skipping the peer comparison")
            continue
        ex = btf_extractor.Ubo2014(path)
        # btf-extractor looks images up by angles in degrees (rounded to 0.1)
        angles = sorted(ex.angles_set)
        worst = 0.0
        worst_flip = 0.0
        for i, (v, l) in enumerate(PAIRS):
            vt, vp = np.degrees(f_views(path)[v])
            lt, lp = np.degrees(f["lights"][l])
            key = (round(float(lt), 1), round(float(lp) % 360, 1), round(float(vt), 1), round(float(vp) % 360, 1))
            match = min(angles, key=lambda a: sum(abs(x - y) for x, y in zip(a, key)))
            img = ex.angles_to_image(*match).astype(np.float64)  # rows mirrored, BGR
            peer = img[::-1, :, ::-1]
            ours = ref[i].astype(np.float64)
            if f["model"] == 11:
                ours = np.clip(ours, 0, 1)
            worst = max(worst, float(np.max(np.abs(peer - ours))))
            worst_flip = max(worst_flip, float(np.max(np.abs(img[:, :, ::-1] - ours))))
        print(f"  btf-extractor vs reference: max abs diff {worst:.3g} (without undoing the row flip: {worst_flip:.3g})")


def f_views(path):
    b = open(path, "rb").read()
    p = 10
    size = struct.unpack_from("<I", b, p)[0]
    q = p + size
    V, L = struct.unpack_from("<I", b, q)[0], struct.unpack_from("<I", b, q + 12)[0]
    return np.stack([np.frombuffer(b, "<f4", 2, q + 4 + v * (12 + 8 * L)) for v in range(V)]).astype(np.float64)


if __name__ == "__main__":
    main()
