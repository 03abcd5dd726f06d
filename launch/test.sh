#!/usr/bin/env bash
# The test suite, as CI runs it (README.md, "Run the tests"):
#   1. launch/setup.sh (installs what a fresh machine lacks, oneDNN included);
#   2. the experiment runner's pure functions (launch/test_experiment.py,
#      Python unittest, under a second);
#   3. the whole workspace: library tests on faer (the reference) and, in
#      nn/tests/onednn.rs, every oneDNN layer against it; the binaries
#      (learner, actor) on learner.backend = "auto", i.e. oneDNN bf16 where
#      libdnnl.so.2 loads;
#   4. the binaries' tests again with NN_BACKEND=faer: the faer path alone
#      (and the bridge's, 3 s, which keep the build shared);
#   5. scripts on real short runs: launch/soak.sh (memory flat after a
#      warm-up, no file left after teardown; 2 minutes of configs/smoke.toml),
#      launch/many-actors.sh (16 actor processes connect, publish, apply
#      parameters and reconcile) and, as root, launch/other-user-test.sh (a second Unix user can
#      neither read, inject nor disturb a run) and launch/two-hosts-test.sh
#      (1 local and 2 remote actors on two "hosts" in their own mount
#      namespaces, joined only by the Zenoh bridges; the remote bridge killed
#      once).
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
echo "test.sh: the experiment runner's unit tests (launch/test_experiment.py)" >&2
python3 -m unittest discover -s launch -p 'test_*.py'
cargo test --release --workspace
echo "test.sh: the binaries' tests again on the faer backend (NN_BACKEND=faer)" >&2
# -p bridge is here for Cargo's feature resolution, not for its tests (they
# take about 3 s): without it the selection leaves out zenoh, whose tree turns
# on features of shared crates (bitflags, rand, rustix...), so 42 crates
# (faer, gemm, naga, wgpu...) resolve differently and are compiled again:
# 3 min 55 s on a 2-core machine. With it, every artifact of this pass is one
# the workspace pass above built (`cargo test --no-run --message-format=json`
# lists a subset of the workspace's file names).
NN_BACKEND=faer cargo test --release -p system-tests -p learner -p actor -p bridge
cargo build --release -q -p actor -p learner -p replay-server -p bridge
echo "test.sh: launch/soak.sh on a 2-minute run of configs/smoke.toml" >&2
soak_dir=$(mktemp -d /tmp/vima-soak.XXXXXX)
bash launch/soak.sh --config configs/smoke.toml --actors 2 --minutes 2 --warmup-minutes 1 \
    --capacity 2000 --every 5 --out "$soak_dir" --no-build
rm -rf "$soak_dir"
echo "test.sh: launch/many-actors.sh, 16 actor processes for 1.5 minutes (the full check: 32 for 3)" >&2
bash launch/many-actors.sh --actors 16 --minutes 1.5
if [ "$(id -u)" = 0 ]; then
    echo "test.sh: launch/other-user-test.sh (as root: a second user against a run)" >&2
    bash launch/other-user-test.sh
    echo "test.sh: launch/two-hosts-test.sh (as root: two hosts in mount namespaces, joined by the bridges)" >&2
    bash launch/two-hosts-test.sh --no-build
else
    echo "test.sh: launch/other-user-test.sh skipped (needs root to create a user)" >&2
fi
