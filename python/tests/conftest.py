"""The Rust CLI the tests compare against, wherever the build put it; its tests skip without one."""
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _binary_candidates():
    """``$MATCHGS_BIN``, ``$CARGO_TARGET_DIR/release/matchgs``, ``<repo>/target/release/matchgs``."""
    if os.environ.get("MATCHGS_BIN"):
        yield os.environ["MATCHGS_BIN"]
    if os.environ.get("CARGO_TARGET_DIR"):
        yield os.path.join(os.path.abspath(os.environ["CARGO_TARGET_DIR"]), "release", "matchgs")
    yield os.path.join(REPO, "target", "release", "matchgs")


@pytest.fixture(scope="session")
def matchgs_bin():
    for path in _binary_candidates():
        if os.path.isfile(path):
            return path
    pytest.skip("no matchgs binary (set MATCHGS_BIN or CARGO_TARGET_DIR, or cargo build --release -p matchgs)")
