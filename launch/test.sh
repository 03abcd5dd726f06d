#!/usr/bin/env bash
# The test suite, as CI runs it (README.md, "Run the tests"):
#   1. launch/setup.sh (installs what a fresh machine lacks, oneDNN included);
#   2. the whole workspace: library tests on faer (the reference) and, in
#      nn/tests/onednn.rs, every oneDNN layer against it; the binaries
#      (learner, actor) on learner.backend = "auto", i.e. oneDNN bf16 where
#      libdnnl.so.2 loads;
#   3. the binaries' tests again with NN_BACKEND=faer: the faer path alone.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
cargo test --release --workspace
echo "test.sh: the binaries' tests again on the faer backend (NN_BACKEND=faer)" >&2
NN_BACKEND=faer cargo test --release -p system-tests -p learner -p actor
