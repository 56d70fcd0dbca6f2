#!/usr/bin/env bash
# One shard of a many-scene dataset: composes and renders every scene s of 0..SCENES-1 with
# s % COUNT == INDEX: `datagen compose` into ROOT/compose/scene_NNNN/, `datagen run` into
# ROOT/scene_NNNN/. Deterministic in (SCENES, the options, s): any split into shards, any interruption and
# resume, gives the same files. Scenes that are finished are skipped; an interrupted one is
# resumed (compose is redone until its compose.json is written last; `datagen run` resumes by
# itself and writes manifest.json last).
#
#   tools/datagen/shard.sh ROOT INDEX COUNT            (env: see below)
#
# Environment (all optional): SCENES (200), ASSETS (~/.cache/matchgs/assets), WIDTH (320),
# HEIGHT (256), GAUSSIANS_INDOOR (500000), GAUSSIANS_OUTDOOR (800000: larger surfaces), VIEWS (40), INDOOR_SHARE (in percent, 60), THREADS (0 = all),
# FEATURES (0: --no-features, the 59-d Gaussian features take ~120 MB a scene), APPEARANCE (1:
# --appearance, lighting and camera response changing between views), MATCHGS_BIN.
# The Slurm and Ray launchers (slurm_array.sh, python/matchgs_train/tools/ray_datagen.py) call
# this once per task.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
ROOT="$1"; INDEX="$2"; COUNT="$3"
SCENES="${SCENES:-200}"
ASSETS="${ASSETS:-$HOME/.cache/matchgs/assets}"
WIDTH="${WIDTH:-320}"; HEIGHT="${HEIGHT:-256}"
GAUSSIANS_INDOOR="${GAUSSIANS_INDOOR:-500000}"; GAUSSIANS_OUTDOOR="${GAUSSIANS_OUTDOOR:-800000}"; VIEWS="${VIEWS:-40}"
INDOOR_SHARE="${INDOOR_SHARE:-60}"; THREADS="${THREADS:-0}"; FEATURES="${FEATURES:-0}"
M="${MATCHGS_BIN:-$here/target/release/matchgs}"
[ -x "$M" ] || { echo "shard.sh: $M not found (cargo build --release -p matchgs, or set MATCHGS_BIN)"; exit 1; }
[[ "$INDEX" =~ ^[0-9]+$ && "$COUNT" =~ ^[0-9]+$ && "$COUNT" -gt 0 && "$INDEX" -lt "$COUNT" ]] || {
  echo "shard.sh: INDEX COUNT must be integers with 0 <= INDEX < COUNT, got '$INDEX' '$COUNT'"; exit 1; }
mkdir -p "$ROOT"
run_flags=(--no-features); [ "${FEATURES:-0}" = 1 ] && run_flags=()
[ "${APPEARANCE:-1}" = 1 ] && run_flags+=(--appearance)
start=$(date +%s); done_here=0
for ((s = INDEX; s < SCENES; s += COUNT)); do
  dir="$ROOT/$(printf 'scene_%04d' "$s")"
  [ -f "$dir/manifest.json" ] && continue
  # kind from the scene index alone: the first INDOOR_SHARE % of every 100 are indoor
  kind=outdoor; gaussians="$GAUSSIANS_OUTDOOR"
  if [ $(( (s * 37) % 100 )) -lt "$INDOOR_SHARE" ]; then kind=indoor; gaussians="$GAUSSIANS_INDOOR"; fi
  src="$ROOT/compose/$(printf 'scene_%04d' "$s")"
  if [ ! -f "$src/compose.json" ]; then
    "$M" datagen compose --assets "$ASSETS" --out "$src" --kind "$kind" --seed "$s" \
      --width "$WIDTH" --height "$HEIGHT" --gaussians "$gaussians" --views "$VIEWS" 2>/dev/null
  fi
  "$M" datagen run --scene "$src/scene.ply" --cameras "$src/cameras.json" --out "$dir" \
    --seed "$s" --overlap-max 0.7 --pairs-per-view 6 --threads "$THREADS" --quiet "${run_flags[@]}"
  done_here=$((done_here + 1))
done
echo "shard $INDEX/$COUNT: $done_here scenes in $(( $(date +%s) - start )) s"
