#!/usr/bin/env bash
# The release-shaped model end to end on this machine (issue "Release-scale speed", part 1): a
# random checkpoint of the released shapes (PRESET=full3b: 26 Gemma2 + 27 SigLIP layers, tied
# 257216-row head; bf16 on disk, sharded, as the released one), exported to int8, bf16 and fp32
# packages, then each package loaded by graspd and queried. Prints one table: export wall time
# and peak RSS, package size, graspd's load time and peak RSS (graspd infer), and the query
# latency at 1 and 2 threads (benches/vcot.rs, median of N after 2 warm-up queries).
#   [PRESET=full3b] [N=3] [QUANTS="int8 bf16 fp32"] [THREADS="1 2"] [WARMUP=2] scripts/bench-3b.sh [OUT]
#   (default OUT target/bench3b; WARMUP=0 and THREADS=2 for a package whose query takes minutes here)
# Memory: generation holds the bf16 weights once (6 GB); each export holds one model at a time
# (fp32 3B: 12 GB; int8 is quantized layer by layer as it loads, peak 12.2 GiB); the packages
# are loaded one at a time.
# PRESET=tiny runs the same steps in a minute (the test that the script works).
set -euo pipefail
cd "$(dirname "$0")/.."
preset="${PRESET:-full3b}"
n="${N:-3}"
quants="${QUANTS:-int8 bf16 fp32}"
threads="${THREADS:-1 2}"
warmup="${WARMUP:-2}"
out="${1:-target/bench3b}"
py=.venv/bin/python
export PYTHONWARNINGS=ignore TRANSFORMERS_VERBOSITY=error
frame=firmware_config/recorded/frame_000.png
ck="$out/$preset"
mkdir -p "$out"
lscpu | sed -n 's/^Flags:\s*//p' | tr ' ' '\n' | grep -E '^(avx512f|avx512_vnni|avx512_bf16|amx_bf16|amx_int8|amx_tile)$' \
  | tr '\n' ' ' > "$out/cpu-flags.txt" || true

# GNU time's peak RSS (kB) and wall time (s) of one command, into $out/NAME.time.
timed() {
  local name=$1; shift
  /usr/bin/time -f '%e %M' -o "$out/$name.time" "$@"
}

if [ ! -f "$ck/config.json" ]; then
  echo "== checkpoint $ck ($preset, bf16, official layout, 2 GB shards)"
  OMP_NUM_THREADS=2 timed generate "$py" models/make_checkpoint.py --preset "$preset" --head mlp --dtype bf16 \
    --untied-head --shard-mb 2000 --out "$ck" --require-valid "$frame" cup 2>&1 | tail -n 1
fi
for q in $quants; do
  pkg="$ck-$q"
  [ -f "$pkg/manifest.json" ] && continue
  echo "== export $pkg"
  args=(--checkpoint "$ck" --tokenizer "$ck-tokenizer" --out "$pkg" --threads 2)
  case $q in int8) args+=(--quantize int8) ;; bf16) args+=(--dtype bf16) ;; esac
  timed "export-$q" "$py" models/export.py "${args[@]}" 2>&1 | tail -n 1 | cut -c1-160
done

cargo build --release --bench vcot 2>/dev/null || cargo build --release --bench vcot
cargo build --release --bin graspd --bin graspd-model 2>/dev/null
for q in $quants; do
  pkg="$ck-$q"
  # Load and one query in a fresh process: peak RSS is the package's resident cost.
  # (Random weights may decode no valid box: the query then fails, and load time and RSS still count.)
  OMP_NUM_THREADS=2 timed "infer-$q" target/release/graspd infer --model "$pkg" --image "$frame" --object cup --json \
    > "$out/infer-$q.json" 2> "$out/infer-$q.err" || echo "graspd infer $q: the query failed (see above); load and RSS are still measured"
  for t in $threads; do
    # --fallback-box: random weights may decode no box; turn 2 then runs on a fixed one (same shapes)
    OMP_NUM_THREADS=$t cargo bench --bench vcot -- "$pkg" --iters "$n" --threads "$t" --warmup "$warmup" --fallback-box 2>/dev/null \
      > "$out/bench-$q-t$t.txt"
  done
done

"$py" - "$out" "$ck" "$quants" <<'PY'
import json, pathlib, re, sys
out, ck, quants = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3].split()
def t(name):
    f = out / f"{name}.time"
    if not f.exists():
        return None, None
    w, kb = f.read_text().splitlines()[-1].split()[:2]  # GNU time puts "Command exited ..." first on failure
    return float(w), int(kb) / 1024 ** 2
def size_gb(p):
    return sum(f.stat().st_size for f in pathlib.Path(p).rglob("*") if f.is_file()) / 1024 ** 3
def median_total(q, th):
    """The bench's row `rust NAME  encode detect crop+enc grasp total` (median ms)."""
    f = out / f"bench-{q}-t{th}.txt"
    for line in (f.read_text().splitlines() if f.exists() else []):
        parts = line.split()
        if parts[:2] == ["rust", f"{ck.name}-{q}"] and len(parts) == 7:
            return float(parts[6])
    return None
flags = (out / "cpu-flags.txt").read_text().strip() if (out / "cpu-flags.txt").exists() else ""
print(f"CPU flags: {flags or 'none of avx512f, avx512_vnni, avx512_bf16, amx_*'}")
g = t("generate")
if g[0] is not None:
    print(f"checkpoint {ck.name}: {size_gb(ck):.2f} GB on disk, generated in {g[0]:.0f} s, peak RSS {g[1]:.2f} GB")
def resident_gb(q):
    """graspd infer's stderr line: "... loaded in S s; resident N MiB after load"."""
    f = out / f"infer-{q}.err"
    m = re.search(r"loaded in ([0-9.]+) s; resident ([0-9.]+) MiB", f.read_text() if f.exists() else "")
    return (float(m[1]), float(m[2]) / 1024) if m else (None, None)
print("| package | export s | export peak RSS GB | size GB | graspd load s | graspd RSS after load GB | graspd load+query s | graspd peak RSS GB | query 1 thread | query 2 threads |")
print("|---|---|---|---|---|---|---|---|---|---|")
for q in quants:
    e, i = t(f"export-{q}"), t(f"infer-{q}")
    try:
        qms = json.loads((out / f"infer-{q}.json").read_text())["timings_ms"]["total"]
    except Exception:
        qms = None
    fmt = lambda v, d=1: "-" if v is None else (f"{v:.{d}f}" if isinstance(v, float) else str(v))
    ls, rs = resident_gb(q)
    print(f"| {ck.name}-{q} | {fmt(e[0], 0)} | {fmt(e[1], 2)} | {size_gb(f'{ck}-{q}'):.2f} | {fmt(ls)} | {fmt(rs, 2)} | "
          f"{fmt(i[0])} (query {fmt(qms, 0)} ms) | "
          f"{fmt(i[1], 2)} | {fmt(median_total(q, 1), 0)} ms | {fmt(median_total(q, 2), 0)} ms |")
PY
