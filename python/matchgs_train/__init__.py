"""MatchGS training and evaluation (python/README.md)."""
