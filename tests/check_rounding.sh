#!/usr/bin/env bash
# The seeded numerical tests under other floating-point rounding: other OpenBLAS kernels and BLAS thread counts.
#
#   tests/check_rounding.sh            the seeded accuracy and robustness tests, under each setting below
#   tests/check_rounding.sh -k robust  extra arguments go to pytest
#
# A seeded result that moves when only the rounding changes has a knife edge in the algorithm
# (a sign, a tie, a threshold). Each setting must pass the same tests as the default one; a
# failure names the setting. OPENBLAS_CORETYPE picks the kernels of another CPU; only those this
# CPU can run are tried (Prescott: SSE3, Sandybridge: AVX, Haswell: AVX2, SkylakeX: AVX-512), each
# with one BLAS thread, and the default kernels with one and two (a thread count changes how
# sums are split). About 35 minutes on 2 cores.
set -uo pipefail
cd "$(dirname "$0")/.."
python=.venv/bin/python
tests=(tests/averaging tests/graph tests/recovery tests/refine tests/test_robustness.py
       tests/test_method_selection.py tests/test_components.py tests/test_baseline.py tests/test_reconstruct_cli.py)
flags=$(grep -m1 '^flags' /proc/cpuinfo 2>/dev/null || true)
settings=("default 1" "default 2" "Prescott 1")
[[ " $flags " == *" avx "* ]] && settings+=("Sandybridge 1")
[[ " $flags " == *" avx2 "* ]] && settings+=("Haswell 1")
[[ " $flags " == *" avx512f "* ]] && settings+=("SkylakeX 1")
log=$(mktemp /tmp/linea-rounding.XXXXXX.log)
failed=()
start=$SECONDS
for setting in "${settings[@]}"; do
  read -r core threads <<<"$setting"
  label="OPENBLAS_CORETYPE=$core OPENBLAS_NUM_THREADS=$threads"
  env_core=()
  [ "$core" != default ] && env_core=(OPENBLAS_CORETYPE="$core")
  echo "== $label"
  t0=$SECONDS
  if env "${env_core[@]}" OPENBLAS_NUM_THREADS="$threads" OMP_NUM_THREADS="$threads" \
      "$python" -m pytest -q -p no:cacheprovider -n 2 --dist loadgroup "${tests[@]}" "$@" >"$log" 2>&1; then
    echo "   passed ($(tail -1 "$log" | sed 's/=//g' | xargs), $((SECONDS - t0)) s)"
  else
    echo "   FAILED ($((SECONDS - t0)) s):"; grep -E "^(FAILED|ERROR)" "$log" | sed 's/^/   /'
    cp "$log" "/tmp/linea-rounding-$core-$threads.log"
    failed+=("$label")
  fi
done
rm -f "$log"
echo "rounding check: ${#settings[@]} settings in $((SECONDS - start)) s"
if [ "${#failed[@]}" -gt 0 ]; then
  printf 'failed under: %s\n' "${failed[@]}"
  exit 1
fi
echo "every setting passed"
