"""MatchGS training, evaluation and reference tooling (python/README.md)."""
import os

# The repository this package is installed from (editable install: python/matchgs_train -> ../..):
# where the tools write their fixtures by default and where the matchgs binary is looked for.
REPO_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
