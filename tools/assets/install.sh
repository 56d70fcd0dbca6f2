#!/usr/bin/env bash
# Installs the asset library that `matchgs datagen compose` builds scenes from, from Debian's
# package registry (docs/datagen.md, "compose"). Nothing here is committed: the packages are
# downloaded, unpacked into collections, and indexed.
#
#   tools/assets/install.sh [ASSETS_DIR]        (default: $MATCHGS_ASSETS or ~/.cache/matchgs/assets)
#
# Each collection is a folder with a `collection.json` (package, version, kind, the Debian
# copyright file, and the prefix that turns a path under `files/` into the path the copyright
# file's `Files:` patterns use) and the files under `files/`. Your own assets can be added the
# same way. Last, `matchgs datagen library` indexes every collection into `library.json`, with
# each file's licence resolved from its package's copyright file. Re-running skips what is there.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
A="${1:-${MATCHGS_ASSETS:-$HOME/.cache/matchgs/assets}}"
MATCHGS="${MATCHGS_BIN:-$here/target/release/matchgs}"
mkdir -p "$A/debs" "$A/collections" "$A/unpacked"
A="$(cd "$A" && pwd)"

# package → what it gives. Sizes (download): sweethome3d 17 MB, sweethome3d-furniture 120 MB,
# ufoai-textures 336 MB, plasma-workspace-wallpapers 94 MB, mate-backgrounds 47 MB.
packages=(sweethome3d sweethome3d-furniture ufoai-textures plasma-workspace-wallpapers mate-backgrounds)

need=()
for p in "${packages[@]}"; do
  ls "$A/debs/${p}_"*.deb >/dev/null 2>&1 || need+=("$p")
done
if [ "${#need[@]}" -gt 0 ]; then
  echo "downloading: ${need[*]}"
  command -v apt-get >/dev/null || { echo "install.sh: apt-get is needed (a Debian-based machine)"; exit 1; }
  (cd "$A/debs" && apt-get download "${need[@]}" 2>/dev/null) || {
    echo "install.sh: apt-get download failed; run 'apt-get update' first (as root)"; exit 1; }
fi

# collection NAME PACKAGE KIND LICENCE_PREFIX: makes collections/NAME with its collection.json;
# the caller fills collections/NAME/files.
collection() {
  local name="$1" pkg="$2" kind="$3" prefix="$4" root="$A/unpacked/$2"
  local deb; deb="$(ls "$A/debs/${pkg}_"*.deb | head -1)"
  local version; version="$(dpkg-deb -f "$deb" Version)"
  local dir="$A/collections/$name"
  mkdir -p "$dir/files"
  cp "$root/usr/share/doc/$pkg/copyright" "$dir/copyright"
  printf '{"package": "%s", "version": "%s", "kind": "%s", "licence_prefix": "%s"}\n' \
    "$pkg" "$version" "$kind" "$prefix" > "$dir/collection.json.tmp"
  mv "$dir/collection.json.tmp" "$dir/collection.json"
}

for p in "${packages[@]}"; do
  [ -d "$A/unpacked/$p" ] && continue
  echo "unpacking $p"
  rm -rf "$A/unpacked/$p.tmp"
  dpkg-deb -x "$(ls "$A/debs/${p}_"*.deb | head -1)" "$A/unpacked/$p.tmp"
  mv "$A/unpacked/$p.tmp" "$A/unpacked/$p"
done

done_marker() { [ -f "$A/collections/$1/collection.json" ]; }

# Furniture: each Sweet Home 3D library (.sh3f, a zip of OBJ models and a catalogue) is one
# collection; the copyright file's patterns are "<Library>/*".
for f in "$A/unpacked/sweethome3d-furniture/usr/share/sweethome3d/furniture/"*.sh3f; do
  lib="$(basename "$f" .sh3f)"
  done_marker "sh3d-$lib" && continue
  echo "collection sh3d-$lib"
  rm -rf "$A/collections/sh3d-$lib"
  collection "sh3d-$lib" sweethome3d-furniture furniture "$lib/"
  unzip -q -o "$f" -d "$A/collections/sh3d-$lib/files"
  # written again last, so that an interrupted unzip is redone
  mv "$A/collections/sh3d-$lib/collection.json" "$A/collections/sh3d-$lib/collection.json.tmp"
  mv "$A/collections/sh3d-$lib/collection.json.tmp" "$A/collections/sh3d-$lib/collection.json"
done

# Textures: Sweet Home 3D's own texture catalogue (floors, tiles, grass, sky) inside its jar.
if ! done_marker sh3d-textures; then
  echo "collection sh3d-textures"
  rm -rf "$A/collections/sh3d-textures"
  collection sh3d-textures sweethome3d texture "src/"
  unzip -q -o "$A/unpacked/sweethome3d/usr/share/sweethome3d/sweethome3d.jar" \
    'com/eteks/sweethome3d/io/resources/textures/*' -d "$A/collections/sh3d-textures/files"
fi

# Textures: UFO:AI's photographic textures (buildings, streets, nature, terrain, materials).
if ! done_marker ufoai-textures; then
  echo "collection ufoai-textures"
  rm -rf "$A/collections/ufoai-textures"
  collection ufoai-textures ufoai-textures texture "base/"
  for pk3 in "$A/unpacked/ufoai-textures/usr/share/games/ufoai/base/"*.pk3; do
    unzip -q -o "$pk3" 'textures/tex_buildings/*' 'textures/tex_streets/*' 'textures/tex_nature/*' \
      'textures/tex_terrain/*' 'textures/tex_material/*' 'textures/tex_furniture/*' \
      -d "$A/collections/ufoai-textures/files"
  done
fi

# Photographs: desktop wallpapers (pictures on walls, views through windows, posters).
if ! done_marker plasma-wallpapers; then
  echo "collection plasma-wallpapers"
  rm -rf "$A/collections/plasma-wallpapers"
  collection plasma-wallpapers plasma-workspace-wallpapers photo ""
  # one size of each wallpaper (the largest of the 16:10 / 16:9 ones is enough)
  for d in "$A/unpacked/plasma-workspace-wallpapers/usr/share/wallpapers/"*/; do
    name="$(basename "$d")"
    img="$(ls "$d/contents/images/"1920x1080.* "$d/contents/images/"*.jpg "$d/contents/images/"*.png 2>/dev/null | head -1 || true)"
    [ -n "$img" ] && cp "$img" "$A/collections/plasma-wallpapers/files/$name.${img##*.}"
  done
fi
if ! done_marker mate-backgrounds; then
  echo "collection mate-backgrounds"
  rm -rf "$A/collections/mate-backgrounds"
  collection mate-backgrounds mate-backgrounds photo ""
  cp -r "$A/unpacked/mate-backgrounds/usr/share/backgrounds/mate/nature" "$A/collections/mate-backgrounds/files/"
fi

[ -x "$MATCHGS" ] || { echo "install.sh: $MATCHGS not found: cargo build --release -p matchgs (or set MATCHGS_BIN)"; exit 1; }
"$MATCHGS" datagen library --assets "$A"
