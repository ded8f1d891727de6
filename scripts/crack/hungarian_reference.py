"""Stored reference totals for the crack module's Hungarian solver.

The cost matrices are generated in Rust from `meso_nodes::rng::Rng` (see
`reference_matrix` and `CASES` in nodes/src/crack/hungarian.rs) and dumped by

    CRACK_DUMP=/tmp/crack_hungarian cargo test -p meso-nodes --lib \
        crack::hungarian::tests::dump_reference_matrices -- --ignored

This script solves each dumped matrix with scipy's linear_sum_assignment and
writes only `seed rows cols ties optimal_total` lines, so the test data stays
small while the matrices are reproduced bit for bit in Rust.
"""

import glob
import os
import sys

import numpy as np
from scipy.optimize import linear_sum_assignment

src = sys.argv[1] if len(sys.argv) > 1 else "/tmp/crack_hungarian"
out = sys.argv[2] if len(sys.argv) > 2 else "nodes/tests/data/crack/hungarian_scipy.txt"

rows_out = []
for path in glob.glob(os.path.join(src, "*.txt")):
    seed, rows, cols, ties = map(int, os.path.basename(path)[:-4].split("_"))
    with open(path) as f:
        values = [float(line) for line in f if line.strip()]
    cost = np.array(values, dtype=np.float64).reshape(rows, cols)
    r, c = linear_sum_assignment(cost)
    total = float(cost[r, c].sum())
    rows_out.append((seed, rows, cols, ties, total))

rows_out.sort()
with open(out, "w") as f:
    f.write("# seed rows cols ties scipy_linear_sum_assignment_total (see scripts/crack/hungarian_reference.py)\n")
    for seed, rows, cols, ties, total in rows_out:
        f.write(f"{seed} {rows} {cols} {ties} {total!r}\n")
print(f"wrote {len(rows_out)} cases to {out}")
