#!/usr/bin/env bash
# tools/check_self_contained.sh - fail when a tracked file points outside the repository.
#
# The repository must stand on its own: documentation, code comments, CI and scripts may cite only
# paths inside it (docs/, tools/, ...). This looks through every file git tracks for references
# to the development machine's shared folder (the parent-directory form and the shared design,
# research and tools paths) and exits 1 listing each hit, 0 when there is none.
# This script itself is excluded, since it has to spell the patterns out.
#
#   tools/check_self_contained.sh
set -euo pipefail
cd "$(dirname "$0")/.."

self=tools/check_self_contained.sh
pattern='\.\./shared|shared/DESIGN|shared/research|shared/tools'

# -I skips binary files. git grep exits 0 on a match, 1 on none, anything else on an error.
rc=0
hits=$(git grep -n -I -E "$pattern" -- . ":(exclude)$self") || rc=$?
case $rc in
  0) echo "References outside the repository (point them at docs/ or tools/ instead):" >&2
     echo "$hits" >&2
     exit 1 ;;
  1) echo "self-contained: no tracked file refers to ../shared, shared/DESIGN, shared/research or shared/tools" ;;
  *) echo "tools/check_self_contained.sh: git grep failed (status $rc)" >&2
     exit 2 ;;
esac
