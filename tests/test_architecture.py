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
