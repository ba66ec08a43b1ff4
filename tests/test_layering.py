"""The layers of docs/ARCHITECTURE.md, checked on the source with ``ast`` (nothing is imported):
``mocha_core`` is pure blocks (no ``mocha_mvs``, no file I/O), the library never reaches up into the
CLI (``mocha_mvs.commands``), the modules of the two packages import each other without a cycle, and
what the GPU machine lacks (plyfile, open3d, trimesh, pycolmap) is imported inside functions. Also:
each head's default number of iterations is written once, in its config, and the CLI's help names it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mocha_core", "mocha_mvs")

# What mocha_core may import: torch (minus the parts that read or write files), the pure parts of the
# standard library, and itself. An allow-list, so a new dependency is a decision, not an accident.
CORE_ALLOWED = {"__future__", "math", "typing", "collections", "dataclasses", "functools", "itertools", "enum",
                "numbers", "torch", "mocha_core"}
# Dotted names (after resolving import aliases) that read or write files.
CORE_FILE_IO = ("open", "torch.load", "torch.save", "torch.from_file", "torch.hub", "torch.serialization",
                "torch.utils.tensorboard", "torch.utils.data", "torch.jit.load", "torch.jit.save", "__import__",
                "importlib")
# Modules that may import the command modules: the entry point and the commands themselves.
CLI = ("mocha_mvs.cli", "mocha_mvs.commands", "mocha_mvs.__main__")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources(*roots: str) -> dict[str, tuple[Path, ast.Module]]:
    """Module name -> (path, parsed source) of every ``.py`` file under ``roots`` (relative to ROOT)."""
    out = {}
    for r in roots:
        base = ROOT / r
        for path in sorted(base.rglob("*.py")) if base.is_dir() else [base]:
            out[_module_name(path)] = (path, ast.parse(path.read_text(), filename=str(path)))
    return out


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module of a ``from ... import`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str, path: Path, tree: ast.AST, top_level_only: bool) -> list[tuple[str, int]]:
    """(imported module, line) of the import statements, each ``from X import Y`` giving X and X.Y
    (one of them is a module). ``top_level_only``: skip imports inside functions and classes, and
    under ``if TYPE_CHECKING:``, which do not run when the module is imported."""
    found = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if top_level_only and isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
                continue
            if top_level_only and isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                visit(ast.Module(body=child.orelse, type_ignores=[]))
                continue
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = _absolute(module, path.name == "__init__.py", child)
                found.append((base, child.lineno))
                found.extend((f"{base}.{a.name}", child.lineno) for a in child.names if a.name != "*")
            visit(child)

    visit(tree)
    return found


def _dotted(node: ast.AST, aliases: dict[str, str]) -> str | None:
    """``a.b.c`` of a Name/Attribute chain, its first name replaced by what it was imported as."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    parts.append(aliases.get(node.id, node.id))
    return ".".join(reversed(parts))


def _aliases(tree: ast.AST) -> dict[str, str]:
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def _matches(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


# ---- mocha_core: blocks only -----------------------------------------------------------------------

CORE = _sources("mocha_core")


def test_the_sources_are_found():
    assert {"mocha_core.geometry", "mocha_core.backbones", "mocha_core.backbones.small"} <= set(CORE)
    assert {"mocha_mvs.inference", "mocha_mvs.commands.mvs", "mocha_mvs.fusion.fuse"} <= set(_sources("mocha_mvs"))


def test_mocha_core_does_not_import_mocha_mvs():
    bad = [f"{path.relative_to(ROOT)}:{line} imports {name}" for module, (path, tree) in CORE.items()
           for name, line in _imports(module, path, tree, top_level_only=False) if _matches(name, ["mocha_mvs"])]
    assert not bad, "mocha_core is below mocha_mvs:\n" + "\n".join(bad)


def test_mocha_core_imports_only_torch_and_pure_stdlib():
    bad = [f"{path.relative_to(ROOT)}:{line} imports {name}" for module, (path, tree) in CORE.items()
           for name, line in _imports(module, path, tree, top_level_only=False)
           if name.split(".")[0] not in CORE_ALLOWED or _matches(name, CORE_FILE_IO)]
    assert not bad, "mocha_core takes tensors, not files:\n" + "\n".join(bad)


def test_mocha_core_does_no_file_io():
    bad = []
    for path, tree in CORE.values():
        aliases = _aliases(tree)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Name, ast.Attribute)) and isinstance(getattr(node, "ctx", None), ast.Load):
                name = _dotted(node, aliases)
                if name is not None and _matches(name, CORE_FILE_IO):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} uses {name}")
    assert not bad, "mocha_core takes tensors, not files:\n" + "\n".join(sorted(set(bad)))


def test_the_core_rules_catch_what_they_are_for():
    src = ("import os\nimport numpy as np\nfrom torch import load as L\nimport torch as t\n"
           "def f(p):\n    from mocha_mvs.io import pfm\n    t.save(p, p)\n    return open(p), L(p), np.load(p)\n")
    tree = ast.parse(src)
    names = [n for n, _ in _imports("mocha_core.x", Path("x.py"), tree, top_level_only=False)]
    assert [n for n in names if n.split(".")[0] not in CORE_ALLOWED] == ["os", "numpy", "mocha_mvs.io",
                                                                        "mocha_mvs.io.pfm"]
    aliases = _aliases(tree)
    used = {_dotted(n, aliases) for n in ast.walk(tree) if isinstance(n, (ast.Name, ast.Attribute))}
    assert {"torch.save", "open", "torch.load"} <= {u for u in used if u and _matches(u, CORE_FILE_IO)}


# ---- the library does not reach up into the CLI ----------------------------------------------------

def _uses_commands(module: str, path: Path, tree: ast.AST) -> list[str]:
    out = [f"{path.relative_to(ROOT)}:{line} imports {name}"
           for name, line in _imports(module, path, tree, top_level_only=False)
           if _matches(name, ["mocha_mvs.commands"])]
    for node in ast.walk(tree):  # importlib.import_module("mocha_mvs.commands...") and f-string variants
        if isinstance(node, ast.Call) and node.args and (_dotted(node.func, {}) or "").endswith("import_module"):
            arg = node.args[0]
            text = arg.value if isinstance(arg, ast.Constant) else ast.unparse(arg)
            if isinstance(text, str) and "mocha_mvs.commands" in text:
                out.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {text}")
    return out


def test_only_the_cli_imports_the_commands():
    sources = _sources("mocha_mvs", "tools", "bench", "train_dtu.py", "fuse.py")
    bad = [line for module, (path, tree) in sources.items() if not _matches(module, CLI)
           for line in _uses_commands(module, path, tree)]
    assert not bad, ("mocha_mvs.commands parse arguments and print; everything else calls the library "
                     "(mocha_mvs.inference, fusion, evaluation):\n" + "\n".join(bad))


def test_the_commands_rule_catches_dynamic_imports():
    tree = ast.parse("import importlib\ndef f(n):\n    return importlib.import_module(f'mocha_mvs.commands.{n}')\n")
    assert len(_uses_commands("mocha_mvs.x", ROOT / "mocha_mvs" / "x.py", tree)) == 1


# ---- what the GPU machine lacks is imported where it is used --------------------------------------

# Not on the GPU machine (tools/prepare_device_carry.sh): imported inside the functions that need them,
# so that importing a module never needs them. The exception is `mocha synth`'s renderer, which never runs
# there; that nothing the GPU machine runs imports the renderer is checked by importing, in a subprocess
# without the four (tests/test_gpu_machine_imports.py).
GPU_MACHINE_LACKS = ("plyfile", "open3d", "trimesh", "pycolmap")
RENDERER = ("mocha_mvs.data.synthetic.render", "mocha_mvs.data.synthetic.scene")


def _module_level_uses(sources: dict[str, tuple[Path, ast.Module]]) -> list[str]:
    return [f"{path.relative_to(ROOT)}:{line} imports {name}" for module, (path, tree) in sources.items()
            if module not in RENDERER
            for name, line in _imports(module, path, tree, top_level_only=True) if _matches(name, GPU_MACHINE_LACKS)]


def test_what_the_gpu_machine_lacks_is_imported_inside_functions():
    sources = {**CORE, **_sources("mocha_mvs", "tools/summarise_training.py", "tools/pack_scans.py")}
    assert set(RENDERER) <= set(sources)
    bad = _module_level_uses(sources)
    assert not bad, ("the GPU machine has no " + ", ".join(GPU_MACHINE_LACKS) + ": import them in the function "
                     "that needs them:\n" + "\n".join(bad))


def test_the_gpu_machine_rule_catches_a_module_level_import():
    tree = ast.parse("import plyfile\nfrom open3d import geometry\ndef f():\n    import trimesh\n")
    assert _module_level_uses({"m": (ROOT / "m.py", tree)}) == ["m.py:1 imports plyfile", "m.py:2 imports open3d",
                                                                 "m.py:2 imports open3d.geometry"]


# ---- no import cycles ------------------------------------------------------------------------------

def _import_graph() -> dict[str, set[str]]:
    """Module -> the modules it imports at module level. A module's own packages are left out: Python
    runs them before the module whatever it imports (``from pkg import sibling`` is an edge to the sibling)."""
    sources = {**CORE, **_sources("mocha_mvs")}
    return {module: {name for name, _ in _imports(module, path, tree, top_level_only=True)
                     if name in sources and name != module and not module.startswith(name + ".")}
            for module, (path, tree) in sources.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def test_no_import_cycles_at_module_level():
    cycles = _cycles(_import_graph())
    assert not cycles, ("modules that import each other at module level (move one import into the function "
                        "that needs it, or the shared code down a layer):\n" + "\n".join(map(" <-> ".join, cycles)))


def test_the_cycle_check_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    tree = ast.parse("import x\ndef f():\n    import y\nclass C:\n    import z\nif TYPE_CHECKING:\n    import w\n")
    assert [n for n, _ in _imports("m", Path("m.py"), tree, top_level_only=True)] == ["x"]


def test_api_depends_on_zoo_not_the_reverse():
    graph = _import_graph()
    assert "mocha_mvs.zoo" in graph["mocha_mvs.api"]
    _, tree = _sources("mocha_mvs/zoo.py")["mocha_mvs.zoo"]
    assert not [n for n, _ in _imports("mocha_mvs.zoo", ROOT / "mocha_mvs" / "zoo.py", tree, top_level_only=False)
                if _matches(n, ["mocha_mvs.api"])]


# ---- one default for iters -------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["mvs", "stereo", "reconstruct"])
def test_iters_help_names_the_checkpoints_config_and_no_number(command):
    from mocha_mvs.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
    iters = next(a for a in sub._actions if a.dest == "iters")
    assert iters.default is None  # None: the checkpoint's config.iters, resolved by mocha_mvs.config.resolve_iters
    # A number here would be wrong for some checkpoint (the bundled mvs-tiny-synth runs 8, MVSConfig says 32);
    # the run's summary line prints the value used (tests/test_flags_defaults.py).
    assert "the checkpoint's config.iters" in iters.help and not any(c.isdigit() for c in iters.help)


def test_convert_help_quotes_both_head_configs():
    from mocha_mvs.cli import build_parser
    from mocha_mvs.mvs import MVSConfig
    from mocha_mvs.stereo import StereoConfig

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["convert"]
    iters = next(a for a in sub._actions if a.dest == "iters")
    assert iters.default is None
    assert f"MoCha-Stereo {StereoConfig.iters}, IGEV-MVS {MVSConfig.iters}" in iters.help


def test_the_docstring_examples_run_with_the_tests():
    tomllib = pytest.importorskip("tomllib")
    options = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--doctest-modules" in options["addopts"].split()
    assert set(PACKAGES) <= set(options["testpaths"])
