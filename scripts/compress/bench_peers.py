"""Python peers for nodes/examples/bench_factorize.rs (called by it, same run).

  bench_peers.py svd    MATRIX.f32 N M K           scikit-learn randomized_svd
  bench_peers.py tucker TENSOR.f32 D0,D1,D2 R0,R1,R2 SWEEPS   tensorly tucker
  bench_peers.py decode FILE.btf IMAGES [OUT.f32]   btf-extractor whole-image decode

"decode" needs btf-extractor (the C++ btf.hh decoder behind a Cython
wrapper), which builds only with numpy < 2 and Cython < 3: install it into its
own virtualenv and point MESO_BTFX_PYTHON at that interpreter, e.g.
  python3 -m venv /tmp/btfx && /tmp/btfx/bin/pip install "numpy<2" "cython<3" poetry-core setuptools wheel
  /tmp/btfx/bin/pip install --no-build-isolation btf-extractor
It prints "seconds=<per image> cpu=<CPU seconds of all threads per image>
images=N" and, with OUT, writes the first
image (view 0, light 0; rows and channels as btf.hh returns them).

Prints "seconds=... residual=..." (residual: Frobenius norm of the
reconstruction error, float64). Run with OPENBLAS_CORETYPE unset (the Rust
side removes it from this command's environment only).
"""
import sys
import time
import numpy as np


def residual_lowrank(A, U, s, Vt):
    e = 0.0
    for r0 in range(0, A.shape[0], 1024):
        rec = (U[r0:r0 + 1024] * s) @ Vt
        e += float(np.sum((A[r0:r0 + 1024].astype(np.float64) - rec) ** 2))
    return np.sqrt(e)


def main():
    what = sys.argv[1]
    if what == "svd":
        from sklearn.utils.extmath import randomized_svd
        path, n, m, k = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
        A = np.fromfile(path, dtype="<f4").reshape(n, m)
        t0 = time.perf_counter()
        U, s, Vt = randomized_svd(A, n_components=k, random_state=0)
        secs = time.perf_counter() - t0
        print(f"seconds={secs} residual={residual_lowrank(A, U, s, Vt)} dtype={U.dtype}")
    elif what == "tucker":
        import tensorly as tl
        from tensorly.decomposition import tucker
        path = sys.argv[2]
        dims = [int(x) for x in sys.argv[3].split(",")]
        ranks = [int(x) for x in sys.argv[4].split(",")]
        sweeps = int(sys.argv[5])
        X = np.fromfile(path, dtype="<f4").reshape(dims)
        t0 = time.perf_counter()
        core, factors = tucker(tl.tensor(X), rank=ranks, init="svd", n_iter_max=sweeps, tol=0.0)
        secs = time.perf_counter() - t0
        R = tl.tucker_to_tensor((core, factors))
        res = float(np.sqrt(np.sum((X.astype(np.float64) - R) ** 2)))
        print(f"seconds={secs} residual={res} dtype={core.dtype}")
    elif what == "decode":
        import btf_extractor
        path, images = sys.argv[2], int(sys.argv[3])
        btf = btf_extractor.Ubo2014(path)
        lights = sum(1 for a in btf.angles_vs_index_dict.values() if a[1] == 0)
        views = len(btf.angles_vs_index_dict) // lights
        picks = [((i * 13) % lights, i % views) for i in range(images)]
        btf._angleindex_to_image_unsafe(0, 0)  # warm the caches as the Rust side does
        t0, c0 = time.perf_counter(), time.process_time()
        for light, view in picks:
            img = btf._angleindex_to_image_unsafe(light, view)
        secs = (time.perf_counter() - t0) / images
        cpu = (time.process_time() - c0) / images
        if len(sys.argv) > 4:
            btf._angleindex_to_image_unsafe(0, 0).astype("<f4").tofile(sys.argv[4])
        print(f"seconds={secs} cpu={cpu} images={images} shape={img.shape}")
    else:
        raise SystemExit(f"unknown benchmark {what}")


if __name__ == "__main__":
    main()
