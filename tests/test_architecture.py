"""The dependency arrow points fm_viewer -> fusionmapping only."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VIEWER_STACK = {"viser", "rerun", "fm_viewer"}


def _imported_top_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    mods: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods.add(node.module.split(".")[0])
    return mods


def test_fusionmapping_never_imports_the_viewer_stack():
    offenders = {
        str(p.relative_to(ROOT)): sorted(_imported_top_modules(p) & VIEWER_STACK)
        for p in (ROOT / "fusionmapping").rglob("*.py")
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"fusionmapping imports the viewer stack: {offenders}"


def test_importing_fusionmapping_loads_no_viewer_module():
    code = "import sys, fusionmapping; print(sorted(m for m in sys.modules if m.split('.')[0] in {'viser','rerun','fm_viewer'}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_fm_viewer_uses_only_the_public_api():
    """fm_viewer reaches fusionmapping only through ``fusionmapping`` itself (its __init__ exports)."""
    bad = []
    for p in (ROOT / "fm_viewer").rglob("*.py"):
        tree = ast.parse(p.read_text(), filename=str(p))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if node.module.startswith("fusionmapping."):
                    bad.append(f"{p.relative_to(ROOT)}: from {node.module} import ...")
            elif isinstance(node, ast.Import):
                bad += [f"{p.relative_to(ROOT)}: import {a.name}" for a in node.names if a.name.startswith("fusionmapping.")]
    assert not bad, "fm_viewer must use only fusionmapping's public exports:\n" + "\n".join(bad)


def test_every_public_export_resolves():
    """Each name in fusionmapping.__all__ imports (a typo in the export table fails here)."""
    import fusionmapping

    missing = [n for n in fusionmapping.__all__ if getattr(fusionmapping, n, None) is None]
    assert not missing, missing


def test_type_checkers_see_every_public_export_from_its_module():
    """The TYPE_CHECKING imports of fusionmapping/__init__.py name the same objects as the lazy
    export table (a name added to one and not the other fails here)."""
    import fusionmapping

    tree = ast.parse((ROOT / "fusionmapping" / "__init__.py").read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    typed = {a.name: "fusionmapping." + node.module for node in block.body if isinstance(node, ast.ImportFrom)
             for a in node.names}
    assert typed == fusionmapping._EXPORTS


# Layers of fusionmapping, lowest first: a module imports only modules of its own layer or below.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "defaults", "geometry", "io", "knn", "cloud_io", "checkpoint", "checkpoint_paths"),
    ("data", "result"),
    ("models", "odometry"),
    ("evaluation.metrics", "evaluation.diagnostics", "evaluation.figures"),   # one frame's scores, drawing
    ("pipeline", "sensor_config"),
    ("train", "evaluation", "commands"),                                      # commands over many frames
    ("cli", ""),                                                              # "" = fusionmapping/__init__.py
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT / "fusionmapping").with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _internal_imports(path: Path) -> set[str]:
    """Modules of fusionmapping (names relative to it) that ``path`` imports, at any depth of its code."""
    name = _module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    package = [p for p in package if p]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)]
            targets = [".".join(base + [node.module])] if node.module else [".".join(base + [a.name]) for a in node.names]
            out |= set(targets)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("fusionmapping."):
            out.add(node.module.removeprefix("fusionmapping."))
    return out


def _layer(module: str) -> int:
    """Index of the most specific LAYERS entry that ``module`` is, or lies inside."""
    best, best_len = None, -1
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".") or n == "") and len(n) > best_len:
                best, best_len = i, len(n)
    assert best is not None, module
    return best


def test_imports_point_down_the_layers():
    bad = []
    for path in (ROOT / "fusionmapping").rglob("*.py"):
        me = _module_name(path)
        for dep in _internal_imports(path):
            if _layer(dep) > _layer(me):
                bad.append(f"{me} (layer {_layer(me)}) imports {dep} (layer {_layer(dep)})")
    assert not bad, "imports against the layers of tests/test_architecture.py:\n" + "\n".join(sorted(bad))


def test_only_training_imports_training():
    """Inference, evaluation and the viewer never need the training code (nor its datasets)."""
    bad = [f"{_module_name(p)} imports {dep}" for p in (ROOT / "fusionmapping").rglob("*.py")
           if not _module_name(p).startswith("train") for dep in _internal_imports(p) if dep.startswith("train")]
    assert not bad, bad


def test_readme_layout_names_every_package_and_top_level_module():
    readme = (ROOT / "README.md").read_text()
    layout = readme.split("## Layout", 1)[1].split("## ", 1)[0]
    pkg = ROOT / "fusionmapping"
    names = [p.name + "/" for p in pkg.iterdir() if p.is_dir() and not p.name.startswith("__")]
    names += [p.name for p in pkg.glob("*.py") if p.name != "__init__.py"]
    missing = [n for n in sorted(names) if n not in layout]
    assert not missing, f"README.md's layout section does not name {missing}"
