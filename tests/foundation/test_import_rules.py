"""The package rules of docs/architecture.md, checked on the source with ``ast`` (every module is parsed, none run).

1. Libraries (``shared`` and its subpackages) import no service: ``services`` depends on ``shared``, never the
   other way round.
2. A service (``services.<name>``) imports libraries and its own modules, never another service. The exceptions
   are the modules whose job is to start and compose services: the orchestrators ``services.demo`` and
   ``services.validate``, and the command line (``services.cli``, ``services.__main__``); plus the pairs in
   ``ALLOWED``, each with its reason.
3. Cores stay pure: no module of ``shared``, the detector backends, the tracker core or the counting core imports
   ``zenoh`` at module level (only ``shared.transport`` talks to Zenoh, and only inside its functions).
4. Test helpers live under ``tests/``: nothing in ``shared`` or ``services`` imports ``tests``.

A failure lists every offending import as ``path:line: importer -> imported``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

#: Packages that start and compose the services (may import any service).
ORCHESTRATORS = ("services.demo", "services.validate", "services.cli", "services.__main__")

#: (importing module or package, imported service) pairs allowed beyond the rule, with the reason.
ALLOWED: dict[tuple[str, str], str] = {
    # `spbtrack schemas` (registered by the router module) names every service config from the command table.
    ("services.router", "services.cli"): "the schemas tool reads SERVICE_CONFIGS",
    # The router's parsers live apart from its handlers so that `spbtrack router --help` imports no Zenoh.
    ("services.router_cli", "services.router"): "the router's command handlers, imported when a command runs",
}

#: Modules and packages that must not import zenoh at module level (prefix match on the dotted name).
CORES = (
    "shared",
    "services.detector",
    "services.tracker.core",
    "services.tracker.fusion",
    "services.tracker.output",
    "services.counting.core",
    "services.ingestor.pipeline",
    "services.ingestor.frames",
)


@dataclass(frozen=True)
class Import:
    """One import statement's target, where it is and whether it runs at import time."""

    path: str
    line: int
    importer: str
    module: str
    module_level: bool


def module_name(path: Path) -> str:
    """The dotted name of a source file (``pkg/__init__.py`` is ``pkg``)."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, level: int, module: str | None) -> str:
    """The absolute target of a (possibly relative) ``from`` import."""
    if level == 0:
        return module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


def imports_of(path: Path) -> list[Import]:
    """Every import in a file; ``module_level`` is False inside function bodies (run only when called)."""
    name = module_name(path)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = str(path.relative_to(REPO))
    out: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend(Import(rel, child.lineno, name, a.name, not in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(name, is_package, child.level, child.module)
                out.append(Import(rel, child.lineno, name, target, not in_function))
            visit(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

    visit(tree, False)
    return out


def all_imports() -> list[Import]:
    """The imports of every module of ``shared`` and ``services``."""
    files = sorted([*REPO.glob("shared/**/*.py"), *REPO.glob("services/**/*.py")])
    return [imp for f in files for imp in imports_of(f)]


def service_of(module: str) -> str | None:
    """``services.<name>`` for a module of a service package or a top-level ``services`` module, else None."""
    parts = module.split(".")
    if parts[0] != "services" or len(parts) < 2:
        return None
    return ".".join(parts[:2])


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _allowed(imp: Import, target_service: str) -> bool:
    return any(_within(imp.importer, importer) and target_service == imported for importer, imported in ALLOWED)


def violations(imports: list[Import]) -> list[str]:
    """Every import that breaks a rule of the module docstring, as ``path:line: importer -> module (rule)``."""
    bad: list[str] = []
    for imp in imports:
        where = f"{imp.path}:{imp.line}: {imp.importer} -> {imp.module}"
        if _within(imp.module, "tests"):
            bad.append(f"{where} (test helpers are for tests only)")
        if _within(imp.importer, "shared"):
            if _within(imp.module, "services"):
                bad.append(f"{where} (a library imports a service)")
        else:
            own, target = service_of(imp.importer), service_of(imp.module)
            if (
                own is not None
                and target is not None
                and own != target
                and not any(_within(imp.importer, o) for o in ORCHESTRATORS)
                and not _allowed(imp, target)
            ):
                bad.append(f"{where} (a service imports another service)")
        if imp.module_level and _within(imp.module, "zenoh") and any(_within(imp.importer, c) for c in CORES):
            bad.append(f"{where} (a core imports zenoh at module level)")
    return bad


def test_packages_import_only_what_the_architecture_allows() -> None:
    bad = violations(all_imports())
    assert not bad, "imports that break the package rules of docs/architecture.md:\n" + "\n".join(bad)


def test_every_allowed_exception_is_still_needed() -> None:
    """An entry of ALLOWED that no import uses any more is stale: delete it so the rule is as strict as it can be."""
    imports = all_imports()
    used = {
        (importer, imported)
        for importer, imported in ALLOWED
        if any(_within(i.importer, importer) and service_of(i.module) == imported for i in imports)
    }
    assert used == set(ALLOWED), f"unused exceptions: {sorted(set(ALLOWED) - used)}"


def test_the_checker_catches_each_kind_of_offence() -> None:
    """The rules fire on hand-made imports of each kind (so a passing tree means something)."""
    cases = [
        Import("shared/x.py", 1, "shared.x", "services.tracker.core", True),
        Import("services/detector/a.py", 2, "services.detector.a", "services.tracker.core", False),
        Import("services/tracker/b.py", 3, "services.tracker.b", "zenoh", False),
        Import("services/tracker/core/c.py", 4, "services.tracker.core.c", "zenoh", True),
        Import("services/counting/d.py", 5, "services.counting.d", "tests.synthetic", False),
    ]
    bad = violations(cases)
    assert [b.split(":")[1] for b in bad] == ["1", "2", "4", "5"], bad
    fine = [
        Import("services/demo/a.py", 1, "services.demo.a", "services.tracker.service", True),
        Import("services/tracker/b.py", 2, "services.tracker.b", "services.tracker.core", True),
        Import("services/tracker/c.py", 3, "services.tracker.c", "shared.kitti.io", True),
        Import("shared/transport.py", 4, "shared.transport", "zenoh", False),
    ]
    assert violations(fine) == []
    assert _resolve("services.tracker.kitti.run", False, 2, "core") == "services.tracker.core"
    assert _resolve("shared.hesai", True, 1, "models") == "shared.hesai.models"


def test_cores_import_without_zenoh() -> None:
    """Importing the pure cores (and everything they import in turn) does not load zenoh."""
    cores = [
        "shared.hesai.decoder",
        "shared.hesai.pcap",
        "shared.kitti.track_eval",
        "shared.kitti.detect_eval",
        "shared.mot.hota",
        "shared.calibration.align",
        "services.detector.geometric",
        "services.tracker.core",
        "services.tracker.fusion",
        "services.counting.core",
        "services.ingestor.pipeline",
    ]
    code = "import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in cores)
    code += "print(sorted(m for m in sys.modules if m == 'zenoh' or m.startswith('zenoh.')))\n"
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", f"zenoh loaded by a core import: {proc.stdout}"
