#!/usr/bin/env bash
# The Python tests as CI runs them (python/README.md, "Tests"), from any directory:
#
#   python/run_tests.sh [PYTEST ARGS...]
#
# MATCHGS_TEST_VENV: the venv to create or reuse (default ~/.venvs/matchgs-test); the package is
# installed into it editable with its [test] extra. MATCHGS_BIN or CARGO_TARGET_DIR: the Rust CLI
# the comparison tests run (default <repo>/target/release/matchgs; they skip without one). Tests
# that need torch skip unless the venv has it. Fails when a test fails and when none passed (all
# skipped, or nothing collected): a green run must have tested something.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${MATCHGS_TEST_VENV:-$HOME/.venvs/matchgs-test}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q -e "$here[test]"

report="$(mktemp -d)"
trap 'rm -rf "$report"' EXIT
status=0
"$venv/bin/python" -m pytest "$here/tests" -q -rs --junit-xml="$report/junit.xml" "$@" || status=$?
# 5 = no tests collected: judged below like "all skipped".
if [ "$status" -ne 0 ] && [ "$status" -ne 5 ]; then
    exit "$status"
fi
passed="$("$venv/bin/python" - "$report/junit.xml" <<'PY'
import sys
import xml.etree.ElementTree as ET

suites = ET.parse(sys.argv[1]).getroot().iter("testsuite")
print(sum(int(s.get(k, 0)) * sign for s in suites
          for k, sign in (("tests", 1), ("failures", -1), ("errors", -1), ("skipped", -1))))
PY
)"
if [ "$passed" -eq 0 ]; then
    echo "run_tests: no test passed (all skipped or none collected)" >&2
    exit 1
fi
echo "run_tests: $passed passed"
