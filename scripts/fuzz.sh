#!/usr/bin/env bash
# Run every fuzz target of fuzz/ for a bounded time (issue 8).
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET ...]
#
# Default: 120 s for each of abtf_reader golden_reader capture_csv lp_file
# capture_toml profile_toml, one after another (libFuzzer, one job each:
# the machine has 2 cores). The targets are built once (cargo fuzz build:
# libFuzzer, AddressSanitizer, debug assertions), then run directly. Needs cargo-fuzz (`cargo install cargo-fuzz`)
# and a nightly toolchain (libFuzzer's instrumentation flags are
# nightly-only); without nightly it tries stable with RUSTC_BOOTSTRAP=1.
#
# Each target's corpus lives in fuzz/corpus/<target> (git-ignored), seeded
# from fuzz/seeds/<target>; crashes land in fuzz/artifacts/<target>/ and
# make the script exit 1. Keep a crashing input as a regression test by
# copying it to tests/fuzz-regressions/<target>/ (tests/fuzz_regressions.rs
# runs every file there). Logs: fuzz/logs/<target>.log.
set -euo pipefail
cd "$(dirname "$0")/.."

secs=${1:-120}
[[ $# -gt 0 ]] && shift
targets=("$@")
if [[ ${#targets[@]} -eq 0 ]]; then
  targets=(abtf_reader golden_reader capture_csv lp_file capture_toml profile_toml)
fi

if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "fuzz.sh: cargo-fuzz is not installed (cargo install cargo-fuzz)" >&2
  exit 2
fi
if rustup run nightly rustc --version >/dev/null 2>&1; then
  toolchain=(+nightly)
  export -n RUSTC_BOOTSTRAP 2>/dev/null || true
else
  echo "fuzz.sh: no nightly toolchain; trying stable with RUSTC_BOOTSTRAP=1" >&2
  toolchain=()
  export RUSTC_BOOTSTRAP=1
fi

mkdir -p fuzz/logs
echo "fuzz.sh: building the targets"
cargo "${toolchain[@]}" fuzz build >fuzz/logs/build.log 2>&1 || {
  tail -30 fuzz/logs/build.log >&2
  exit 2
}

triple=$(rustc -vV | sed -n 's/^host: //p')
bindir=fuzz/target/$triple/release
status=0
summary=()
for t in "${targets[@]}"; do
  corpus=fuzz/corpus/$t
  mkdir -p "$corpus" "fuzz/artifacts/$t"
  if [[ -d fuzz/seeds/$t ]]; then
    cp -n fuzz/seeds/"$t"/* "$corpus"/ 2>/dev/null || true
  fi
  before=$(find "fuzz/artifacts/$t" -type f | wc -l)
  echo "fuzz.sh: $t for ${secs} s"
  # The binaries built above, run directly: `cargo fuzz run` would rebuild
  # the library whenever a source file changed in the meantime.
  set +e
  "$bindir/$t" "$corpus" -artifact_prefix="fuzz/artifacts/$t/" \
    -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 -max_len=65536 \
    -print_final_stats=1 >"fuzz/logs/$t.log" 2>&1
  rc=$?
  set -e
  after=$(find "fuzz/artifacts/$t" -type f | wc -l)
  execs=$(grep -a 'stat::number_of_executed_units' "fuzz/logs/$t.log" | tail -1 | awk '{print $2}')
  speed=$(grep -a 'stat::average_exec_per_sec' "fuzz/logs/$t.log" | tail -1 | awk '{print $2}')
  cov=$(grep -aoE 'cov: [0-9]+' "fuzz/logs/$t.log" | tail -1 | awk '{print $2}')
  units=$(find "$corpus" -type f | wc -l)
  found=$((after - before))
  summary+=("$t: ${execs:-?} executions (${speed:-?}/s), coverage ${cov:-?}, corpus $units, new crashes $found, exit $rc")
  if [[ $found -gt 0 || $rc -ne 0 ]]; then
    status=1
  fi
done

# The targets' scratch folders (one per fuzzer process).
for d in /dev/shm/abtf-fuzz-* "${TMPDIR:-/tmp}"/abtf-fuzz-*; do
  [[ -d $d ]] || continue
  pid=${d##*-}
  kill -0 "$pid" 2>/dev/null || rm -rf "$d"
done

echo
printf '%s\n' "${summary[@]}"
[[ $status -eq 0 ]] || echo "fuzz.sh: crashes or errors: see fuzz/artifacts/ and fuzz/logs/" >&2
exit $status
