#!/bin/sh
# Whole-process cost of a cold run and a fully cached re-run of a recipe,
# side by side: wall time and peak RSS from /usr/bin/time -v.
#   scripts/bench/engine_cache.sh [MESO_BINARY] [RECIPE] [extra meso run args...]
# Defaults: target/release/meso, graphs/quickstart.ron. Each binary gets a
# fresh cache and output directory under a temporary directory.
set -eu
MESO=${1:-target/release/meso}
RECIPE=${2:-graphs/quickstart.ron}
[ $# -ge 2 ] && shift 2 || shift $#
WORK=$(mktemp -d "${TMPDIR:-/tmp}/meso-bench.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
measure() {
    /usr/bin/time -v "$MESO" run "$RECIPE" --quiet --cache "$WORK/cache" --out "$WORK/out" "$@" \
        >/dev/null 2>"$WORK/time.txt" || { cat "$WORK/time.txt"; exit 1; }
    wall=$(sed -n 's/.*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$WORK/time.txt")
    rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$WORK/time.txt")
    echo "$wall $((rss / 1024))"
}
echo "binary: $MESO  recipe: $RECIPE  load: $(cut -d' ' -f1-3 /proc/loadavg)"
cold=$(measure "$@")
warm=$(measure "$@")
echo "cold run:         wall ${cold% *}  peak RSS ${cold#* } MiB"
echo "fully cached run: wall ${warm% *}  peak RSS ${warm#* } MiB"
