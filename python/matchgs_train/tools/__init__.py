"""One-off generators and converters run as ``python -m matchgs_train.tools.NAME`` (python/README.md)."""
