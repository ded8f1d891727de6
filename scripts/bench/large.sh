#!/bin/sh
# A recipe whose intermediate is a large synthetic BTF (SIZE x SIZE texels,
# Bonn 81 x 81, 3 channels: SIZE=128 is 1.3 GB, 228 is 4.0 GB, 362 is 10 GB),
# rendered once. Measures, as whole processes: the cold run under a memory
# budget, the fully cached re-run, and a re-run after editing the render's
# view (only Render and its SaveImage run; Render reads the cached BTF
# file-backed).
#   scripts/bench/large.sh [MESO_BINARY] [SIZE] [BUDGET]
set -eu
MESO=${1:-target/release/meso}
SIZE=${2:-128}
BUDGET=${3:-6GiB}
HERE=$(cd "$(dirname "$0")/../.." && pwd)
WORK=$(mktemp -d "${TMPDIR:-/tmp}/meso-large.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
recipe() {
    cat >"$WORK/large.ron" <<RON
Recipe(
    version: 2,
    nodes: {
        "gravel": LoadImage(path: "$HERE/examples/data/gravel.png"),
        "btf": Synth(heightmap: "gravel", width: $SIZE, height: $SIZE, depth: 6.0,
            brdf: Lambertian(albedo: (0.55, 0.50, 0.42)), views: Bonn81, lights: Bonn81, seed: 1),
        "sphere": Render(btf: "btf", width: 128, height: 128, shape: Sphere,
            view: (theta_deg: $1, phi_deg: 0.0), lights: [(direction: (theta_deg: 45.0, phi_deg: 135.0))]),
        "save": SaveImage(image: "sphere", path: "sphere.png"),
    },
    outputs: ["save"],
)
RON
}
measure() {
    /usr/bin/time -v "$MESO" run "$WORK/large.ron" --quiet --cache "$WORK/cache" --out "$WORK/out" \
        --memory-budget "$BUDGET" >/dev/null 2>"$WORK/time.txt" || { cat "$WORK/time.txt"; exit 1; }
    wall=$(sed -n 's/.*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$WORK/time.txt")
    rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$WORK/time.txt")
    echo "$1: wall $wall  peak RSS $((rss / 1024)) MiB"
}
echo "binary: $MESO  size: $SIZE  budget: $BUDGET  load: $(cut -d' ' -f1-3 /proc/loadavg)"
recipe 0.0
measure "cold run               "
measure "fully cached re-run    "
recipe 20.0
measure "render view edited     "
du -sh "$WORK/cache/objects" | sed 's/^/cache objects: /'
