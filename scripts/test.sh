#!/usr/bin/env bash
# The README's test command: every unit and integration test of the workspace on the
# CPU path. Uses ../shared/data (or $KIGAN_DATA) when present; tests that need it say
# why they skip otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --workspace --bins
cargo test --workspace --no-fail-fast
