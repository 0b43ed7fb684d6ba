"""The package's shape: no import cycles, no private names shared between modules, one definition
each of the shared helpers (one_line, varints, thread control), and search modules of readable size.

The installed tree is reccodec/ with formats/ as reccodec.formats and cli/ as reccodec.cli. Every
import counts, at module level or inside a function: a lazy import that closes a circle still ties
the two modules together.
"""

import ast
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"reccodec": "reccodec", "reccodec.formats": "formats", "reccodec.cli": "cli"}


def _modules() -> dict:
    """module name → (path, is_package)."""
    mods = {}
    for pkg, d in ROOTS.items():
        top = REPO / d
        for dp, _, fs in os.walk(top):
            if "__pycache__" in dp:
                continue
            rel = os.path.relpath(dp, top)
            base = pkg if rel == "." else pkg + "." + rel.replace(os.sep, ".")
            for f in fs:
                if f.endswith(".py"):
                    mods[base if f == "__init__.py" else base + "." + f[:-3]] = (Path(dp) / f, f == "__init__.py")
    return mods


MODS = _modules()
TREES = {m: ast.parse(p.read_text(), str(p)) for m, (p, _) in MODS.items()}


def _source(m: str, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom reads from."""
    if not node.level:
        return node.module or ""
    base = m if MODS[m][1] else m.rsplit(".", 1)[0]
    for _ in range(node.level - 1):
        base = base.rsplit(".", 1)[0]
    return base + "." + node.module if node.module else base


def _owner(name: str) -> str:
    """The package module that ``name`` (a dotted import target) lives in, or ''."""
    while name and name not in MODS:
        name = name.rsplit(".", 1)[0] if "." in name else ""
    return name


def _graph() -> dict:
    g = {m: set() for m in MODS}
    for m, tree in TREES.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                src = _source(m, node)
                targets = [src] + [src + "." + a.name for a in node.names]
            else:
                continue
            for t in map(_owner, targets):
                if t and t != m and not m.startswith(t + "."):  # a module's own package __init__ is no cycle
                    g[m].add(t)
    return g


def _cycles(g: dict) -> list:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in g:
        if root in index:
            continue
        work = [(root, iter(sorted(g[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(g[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _functions(match) -> list:
    """(module, function name) of every function definition whose name ``match`` accepts."""
    return sorted((m, n.name) for m, tree in TREES.items() for n in ast.walk(tree)
                  if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and match(n.name))


def test_the_scan_sees_the_whole_tree():
    for m in ("reccodec.search.database", "reccodec.formats.registry", "reccodec.cli.common", "reccodec.threads"):
        assert m in MODS


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_private_names_cross_modules():
    found = []
    for m, tree in TREES.items():
        aliases = {}  # local name → package module it stands for
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                src = _source(m, node)
                if _owner(src) != src:
                    continue  # not a module of the package
                for a in node.names:
                    if _private(a.name) and src != m:
                        found.append(f"{m}: from {src} import {a.name}")
                    if src + "." + a.name in MODS:
                        aliases[a.asname or a.name] = src + "." + a.name
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname and a.name in MODS:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name)
                    and aliases.get(node.value.id, m) != m):
                found.append(f"{m}: {aliases[node.value.id]}.{node.attr}")
    assert not found, "private names used across modules:\n" + "\n".join(sorted(set(found)))


def test_one_line_is_defined_once():
    assert _functions(lambda n: n.lstrip("_") == "one_line") == [("reccodec.errors", "one_line")]


def test_varints_are_defined_once():
    defs = _functions(lambda n: "varint" in n.lower() or "leb128" in n.lower())
    assert sorted(defs) == [("reccodec.codecs.varint", f) for f in ("read_varint", "read_varints", "write_varint", "write_varints")]


def test_varint_arrays_match_one_at_a_time():
    import numpy as np

    from reccodec.codecs.varint import VarintError, read_varint, read_varints, write_varint, write_varints

    rng = np.random.default_rng(1)
    vals = np.concatenate([rng.integers(0, 1 << 34, 500), [0, 127, 128, 1 << 21], rng.integers(0, 300, 50)])
    blob = write_varints(vals)
    assert blob == b"".join(write_varint(int(v)) for v in vals)
    out, end = read_varints(blob + b"tail", 0, len(vals))
    assert end == len(blob) and np.array_equal(out, vals)
    long_form = write_varint(5)[:0] + bytes([0x85, 0x80, 0x80, 0x80, 0x80, 0x00])  # 6 bytes: the one-at-a-time path
    assert read_varints(long_form, 0, 1)[0].tolist() == [5] == [read_varint(long_form, 0)[0]]
    import pytest

    with pytest.raises(VarintError, match="truncated"):
        read_varints(blob[:-1], 0, len(vals))
    with pytest.raises(VarintError, match="too large"):
        read_varints(write_varint(1 << 41), 0, 1)


def test_thread_control_lives_in_threads():
    """Thread pools are sized in reccodec.threads only; a training script may set torch's
    thread count once at start-up (its configuration)."""
    found = []
    for m, tree in TREES.items():
        if m == "reccodec.threads":
            continue
        startup = m.startswith("reccodec.learn.train")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr == "set_num_threads" and not startup:
                found.append(f"{m}:{node.lineno}: set_num_threads")
            elif isinstance(node, ast.Constant) and node.value in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                                  "MKL_NUM_THREADS"):
                found.append(f"{m}:{node.lineno}: {node.value}")
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + ([node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n.split(".")[0] == "threadpoolctl" for n in names):
                    found.append(f"{m}:{node.lineno}: threadpoolctl")
    assert not found, "thread control outside reccodec.threads:\n" + "\n".join(found)


def test_search_modules_stay_small():
    long = {p.name: n for p in (REPO / "reccodec" / "search").glob("*.py")
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long, f"reccodec/search/ files over 400 lines: {long}"
