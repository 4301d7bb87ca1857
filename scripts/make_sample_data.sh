#!/usr/bin/env bash
# Regenerate sample_data/ with the project's own simulator (default parameters, seed 0).
set -euo pipefail
cd "$(dirname "$0")/.."
ICI=${ICI:-.venv/bin/ici}
for kind in stereo orthogonal ici parking; do
  # rendered anew even when the parameters are unchanged: the simulator itself may have changed
  rm -rf "sample_data/$kind"
  "$ICI" simulate "$kind" "sample_data/$kind"
done
du -sh sample_data
