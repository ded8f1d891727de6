"""Reference errors for the compress tests, from numpy / scikit-learn / tensorly.

Writes nodes/tests/data/compress/matrix.f32 (a fixed 96 x 60 little-endian f32
channel matrix: 96 texels = 12 x 8, 60 columns = 6 views x 10 lights) and
reference.txt ("name value" lines): RMS errors (root mean square over all
entries of the mean-centred reconstruction residual) of

* global rank-k truncated SVD (numpy.linalg.svd),
* regular blocks (4 row bands x 2 column groups, per-block mean + rank rb SVD),
* k-means row clusters (scikit-learn KMeans) + per-cluster mean + rank rb SVD,
* local PCA (Kambhatla-Leen Lloyd iterations on reconstruction error, numpy),
* Tucker on the centred (96, 6, 10) and (8, 12, 6, 10) tensors (tensorly.tucker, SVD init).

Run: python3 scripts/compress/make_reference.py
"""
import os
import numpy as np
from sklearn.cluster import KMeans
import tensorly as tl
from tensorly.decomposition import tucker

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "nodes", "tests", "data", "compress")
rng = np.random.default_rng(20081)
n, V, L = 96, 6, 10
m = V * L
# three materials, interleaved texel by texel, each near a 3-D affine subspace
A = np.zeros((n, m))
for c in range(3):
    mean = rng.normal(size=m) * 2 + 8 * c
    basis = rng.normal(size=(3, m)) * np.array([[3.0], [1.5], [0.7]])
    rows = np.arange(c, n, 3)
    coef = rng.normal(size=(len(rows), 3))
    A[rows] = mean + coef @ basis
A += 0.05 * rng.normal(size=A.shape)
A = A.astype(np.float32)
os.makedirs(OUT, exist_ok=True)
A.astype("<f4").tofile(os.path.join(OUT, "matrix.f32"))
X = A.astype(np.float64)


def block_err2(rows, cols, rb):
    B = X[np.ix_(rows, cols)]
    B = B - B.mean(axis=0)
    s = np.linalg.svd(B, compute_uv=False)
    return float(np.sum(s[rb:] ** 2))


def rms(err2):
    return np.sqrt(err2 / (n * m))


ref = {}
for k in (3, 6):
    ref[f"global_r{k}"] = rms(block_err2(np.arange(n), np.arange(m), k))
rb = 3
e = 0.0
for bi in range(4):
    rows = np.array([j for j in range(n) if j * 4 // n == bi])
    for bj in range(2):
        cols = np.array([r for r in range(m) if r * 2 // m == bj])
        e += block_err2(rows, cols, rb)
ref["regular_4x2_rb3"] = rms(e)

km = KMeans(n_clusters=3, n_init=10, random_state=0).fit(X)
ref["kmeans3_rb2"] = rms(sum(block_err2(np.where(km.labels_ == c)[0], np.arange(m), 2) for c in range(3)))

# local PCA: start from k-means, Lloyd steps on the reconstruction error
labels = km.labels_.copy()
for _ in range(10):
    spaces = []
    for c in range(3):
        R = X[labels == c]
        mu = R.mean(axis=0)
        _, _, vt = np.linalg.svd(R - mu, full_matrices=False)
        spaces.append((mu, vt[:1]))
    errs = np.stack([np.sum((X - mu) ** 2, 1) - np.sum(((X - mu) @ W.T) ** 2, 1) for mu, W in spaces], 1)
    new = errs.argmin(1)
    if np.array_equal(new, labels):
        break
    labels = new
ref["localpca3_rb1"] = rms(sum(block_err2(np.where(labels == c)[0], np.arange(m), 1) for c in range(3)))

Xc = X - X.mean(axis=0)
for name, shape, ranks in (
    ("tucker3_8_3_4", (n, V, L), [8, 3, 4]),
    ("tucker3_12_4_4", (n, V, L), [12, 4, 4]),
    ("tucker4_6_6_3_4", (8, 12, V, L), [6, 6, 3, 4]),
):
    T = tl.tensor(Xc.reshape(shape))
    core, factors = tucker(T, rank=ranks, init="svd", n_iter_max=100, tol=1e-10)
    R = tl.tucker_to_tensor((core, factors))
    ref[name] = float(np.sqrt(np.mean((T - R) ** 2)))

with open(os.path.join(OUT, "reference.txt"), "w") as f:
    for k, v in ref.items():
        f.write(f"{k} {v:.9e}\n")
        print(k, v)
