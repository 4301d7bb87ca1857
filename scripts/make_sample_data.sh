#!/usr/bin/env bash
# Regenerate sample_data/ with the project's own simulator (default parameters, seed 0).
set -euo pipefail
cd "$(dirname "$0")/.."
ICI=${ICI:-.venv/bin/ici}
for kind in stereo orthogonal ici parking; do
  "$ICI" simulate "$kind" "sample_data/$kind" --overwrite
done
du -sh sample_data
