#!/usr/bin/env bash
# stepstone on aarch64, emulated (qemu user mode): the evaluator's, the shared crate's and part
# of the learner's tests run on an aarch64 build, and short runs with the exact `portable`
# kernel must write byte for byte the files the native x86-64 build writes (in-process, and
# through two aarch64 evaluator processes over iceoryx2). Usage: .ci/aarch64.sh path/to/native/stepstone
set -euo pipefail
native=$(realpath "$1")
cd "$(dirname "$0")/.."
target=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu

if ! command -v qemu-aarch64 > /dev/null || ! command -v aarch64-linux-gnu-gcc > /dev/null \
  || [ ! -d "$sysroot/lib" ]; then
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends qemu-user gcc-aarch64-linux-gnu libc6-dev-arm64-cross
fi
# The aarch64 standard library comes from rustup's server, not from one of the package
# registries CI is promised; where it cannot be fetched the check says so loudly and is skipped.
if ! rustup target add "$target"; then
  echo "aarch64: SKIPPED: rustup cannot install the $target standard library" >&2
  exit 0
fi
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot"

# Optimised (the `cross` profile: release code, built faster), as the emulated code runs about
# 300 times slower than native. The evaluator's tests but the allocation counts (about 70 s
# emulated, and nothing in them depends on the architecture), the shared crate's, and the
# learner's that need no process of their own.
cross=(--profile cross --target "$target")
cargo test -q "${cross[@]}" -p stepstone-shared
cargo test -q "${cross[@]}" -p stepstone-evaluator --lib --test kernels --test lane_rewards \
  --test reward_reference --test rollout
cargo test -q "${cross[@]}" -p stepstone --lib --test ccea
cargo build -q "${cross[@]}" -p stepstone
arm="$PWD/target/$target/cross"

work=$(mktemp -d /tmp/stepstone-aarch64.XXXXXX)
trap 'rm -rf "$work"' EXIT
# The learner spawns its evaluators by path; this one runs the aarch64 evaluator emulated.
printf '#!/bin/sh\nexec qemu-aarch64 -L %s %s/stepstone-evaluator "$@"\n' "$sysroot" "$arm" > "$work/evaluator"
chmod +x "$work/evaluator"
# fig5.10 (failures at generation 2000 of 4000), shortened: failures at 15 of 30.
sed 's/^generations = 4000/generations = 30/; s/^generation = 2000/generation = 15/' \
  learner/presets/fig5.10.toml > "$work/fig5.10-short.toml"

failed=0
compare() { # name, then `stepstone run` arguments (a rover run's with `--kernel portable`)
  local name=$1
  shift
  # Bounded: a hang (say, emulated processes that never meet) fails the check, not CI's clock.
  timeout 300 "$native" run "$@" --trials 1 --no-plots --out "$work/$name-x86_64" 2> /dev/null
  STEPSTONE_EVALUATOR="$work/evaluator" timeout 600 qemu-aarch64 -L "$sysroot" "$arm/stepstone" \
    run "$@" --trials 1 --no-plots --out "$work/$name-aarch64" 2> /dev/null
  local files=0
  for file in "$work/$name-x86_64"/*.csv "$work/$name-x86_64"/*.json; do
    files=$((files + 1))
    if ! cmp "$file" "$work/$name-aarch64/${file##*/}"; then
      failed=1
    fi
  done
  if [ "$files" -lt 3 ]; then
    echo "aarch64: $name wrote only $files result files" >&2
    failed=1
  fi
  echo "aarch64: $name: $files files compared"
}
portable="--kernel portable"
compare fig5.3 fig5.3 --generations 30 --in-process --workers 1 $portable
compare fig5.3-processes fig5.3 --generations 30 --workers 2 $portable
compare fig5.4 fig5.4 --generations 20 --in-process --workers 1 $portable
compare fig5.7 fig5.7 --generations 20 --in-process --workers 1 $portable
compare fig5.10 "$work/fig5.10-short.toml" --in-process --workers 1 $portable
# The stateless domain has no rollouts, so no kernel (`--kernel` with it only draws a warning).
compare fig4.3 fig4.3 --generations 200 --in-process --workers 1
if [ "$failed" != 0 ]; then
  echo "aarch64: the portable kernel's results differ from x86-64's" >&2
  exit 1
fi
echo "aarch64: the portable kernel's results are the same bits as x86-64's"
