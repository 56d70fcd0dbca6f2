#!/usr/bin/env python3
"""Reports module-level import cycles in core/src, and files over 800 lines in the library crates'
sources (core, weights-format, convert, splat, runtime); exit 1 on any.

Each .rs file is one module (`a/mod.rs` is `a`). An edge `m -> n` is a `use crate::..`,
`use super::..` or `use self::..` or `use child::..` in `m` (nested `{..}` groups included) or an inline
`crate::a::b` path in its code, resolved to the deepest module that exists; a name a module
re-exports with `pub use` resolves to the module it comes from, so importing through a facade
(`crate::Error`, `kernels::Backend`) counts as importing the defining module. Inline `mod x { .. }`
blocks are modules of their own (`use super::` inside one names the file's module). Comments
are ignored.
"""
import re
import sys
from pathlib import Path

MAX_LINES = 800
REPO = Path(__file__).resolve().parent.parent
ROOT = REPO / "core" / "src"
SIZE_CHECKED = [REPO / d / "src" for d in ("core", "weights-format", "convert", "splat", "runtime")]


def module_of(path):
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] in ("mod", "lib"):
        parts.pop()
    return tuple(parts)


def strip_comments(text):
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"//[^\n]*", "", text)


def inline_modules(code):
    """(start, end, name) of every inline `mod name { .. }` block."""
    spans = []
    for m in re.finditer(r"\bmod\s+(\w+)\s*\{", code):
        depth, i = 1, m.end()
        while depth and i < len(code):
            depth += {"{": 1, "}": -1}.get(code[i], 0)
            i += 1
        spans.append((m.start(), i, m.group(1)))
    return spans


def use_trees(code):
    """Yields (public, path, alias, inline module path) for every path of every `use` item, e.g.
    `use a::{b, c::d as e}` -> a::b, a::c::d."""
    spans = inline_modules(code)
    for m in re.finditer(r"\b(pub(?:\([^)]*\))?\s+)?use\s+([^;]+);", code):
        public = m.group(1) is not None
        inner = tuple(name for s, e, name in spans if s < m.start() < e)
        for path, alias in expand(re.sub(r"\s+", "", m.group(2))):
            yield public, path, alias, inner


def expand(tree):
    depth, start = 0, None
    for i, ch in enumerate(tree):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                prefix = tree[:start]
                for part in split_top(tree[start + 1 : i]):
                    for path, alias in expand(part):
                        yield (prefix + path if path != "self" else prefix.rstrip(":")), alias
                return
    if "as" in tree and re.search(r"[a-zA-Z0-9_]as[A-Za-z_]", tree):
        path, alias = re.split(r"(?<=[a-zA-Z0-9_])as(?=[A-Za-z_])", tree, maxsplit=1)
        yield path, alias
    else:
        yield tree, tree.split("::")[-1]


def split_top(s):
    parts, depth, cur = [], 0, ""
    for ch in s:
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        depth += ch == "{"
        depth -= ch == "}"
        cur += ch
    if cur:
        parts.append(cur)
    return [p for p in parts if p]


def absolute(mod, path, modules):
    segs = path.split("::")
    if tuple(mod) + (segs[0],) in modules:  # a child module, named from its parent
        return list(mod) + segs
    if segs[0] == "crate":
        return segs[1:]
    if segs[0] in ("super", "self"):
        base = list(mod)
        while segs and segs[0] in ("super", "self"):
            if segs.pop(0) == "super":
                base.pop()
        return base + segs
    return None  # an external crate, `core`, or a local name


def main():
    files = sorted(ROOT.rglob("*.rs"))
    modules = {module_of(f): f for f in files}
    codes = {module_of(f): strip_comments(f.read_text()) for f in files}
    reexports = {}  # module -> {name: absolute path}
    for mod, code in codes.items():
        for public, path, alias, inner in use_trees(code):
            target = absolute(mod + inner, path, modules)
            if public and target is not None:
                reexports.setdefault(mod, {})[alias] = target

    def resolve(segs, seen=()):
        segs = list(segs)
        for cut in range(len(segs), -1, -1):
            mod = tuple(segs[:cut])
            if mod in modules:
                rest = segs[cut:]
                if rest and rest[0] in reexports.get(mod, {}) and (mod, rest[0]) not in seen:
                    return resolve(reexports[mod][rest[0]] + rest[1:], seen + ((mod, rest[0]),))
                return mod
        return ()

    edges = {m: set() for m in modules}
    for mod, code in codes.items():
        targets = [absolute(mod + inner, p, modules) for _, p, _, inner in use_trees(code)]
        targets += [p.split("::")[1:] for p in re.findall(r"(?<![:\w])crate(?:::\w+)+", code)]
        for t in targets:
            if t is not None:
                dep = resolve(t)
                if dep != mod:
                    edges[mod].add(dep)

    cycles = strongly_connected(edges)
    name = lambda m: "crate::" + "::".join(m) if m else "crate"
    bad = False
    for comp in cycles:
        bad = True
        print("cycle:", " <-> ".join(sorted(name(m) for m in comp)))
        for m in sorted(comp):
            print("   ", name(m), "->", ", ".join(sorted(name(d) for d in edges[m] if d in comp)))
    sized = sorted(f for d in SIZE_CHECKED for f in d.rglob("*.rs"))
    for f in sized:
        n = len(f.read_text().splitlines())
        if n > MAX_LINES:
            bad = True
            print(f"too long: {f.relative_to(REPO)} has {n} lines (max {MAX_LINES})")
    print(f"core: {len(modules)} modules, {sum(len(e) for e in edges.values())} edges; {len(sized)} files sized: "
          + ("FAILED" if bad else "no cycles, no file over %d lines" % MAX_LINES))
    return 1 if bad else 0


def strongly_connected(edges):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in list(edges):
        if v not in index:
            visit(v)
    return out


if __name__ == "__main__":
    sys.exit(main())
