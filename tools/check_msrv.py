#!/usr/bin/env python3
"""One MSRV for the whole workspace, and no dependency that needs a newer compiler.

Reads `cargo metadata` (the resolved dependency graph of Cargo.lock): every workspace member must
inherit the workspace's `rust-version`, and every package it builds must declare a
`rust-version` no newer than that one (packages that declare none are reported, not failed).
Only this machine's toolchain can be installed here, so the MSRV is checked against what the
dependencies declare rather than by building with an old compiler. Exit 1 on any violation.
"""
import json
import subprocess
import sys


def version(v):
    return tuple(int(x) for x in v.split("."))


def main():
    meta = json.loads(subprocess.run(["cargo", "metadata", "--format-version", "1", "--locked"],
                                     check=True, capture_output=True, text=True).stdout)
    members = set(meta["workspace_members"])
    pkgs = {p["id"]: p for p in meta["packages"]}
    msrvs = {pkgs[m]["rust_version"] for m in members}
    problems = []
    if len(msrvs) != 1 or None in msrvs:
        problems.append("workspace members disagree on rust-version: " +
                        ", ".join(f"{pkgs[m]['name']}={pkgs[m]['rust_version']}" for m in sorted(members)))
    msrv = max((version(v) for v in msrvs if v), default=(0,))
    undeclared = []
    for node in meta["resolve"]["nodes"]:
        p = pkgs[node["id"]]
        if node["id"] in members:
            continue
        rv = p.get("rust_version")
        if rv is None:
            undeclared.append(p["name"])
        elif version(rv) > msrv:
            problems.append(f"{p['name']} {p['version']} needs Rust {rv}, newer than the MSRV {'.'.join(map(str, msrv))}")
    for line in problems:
        print(f"msrv: {line}", file=sys.stderr)
    print(f"msrv: {'.'.join(map(str, msrv))} for {len(members)} crates; "
          f"{len(meta['resolve']['nodes']) - len(members)} dependencies checked, "
          f"{len(undeclared)} declare no rust-version")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
