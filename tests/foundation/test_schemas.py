"""The committed JSON Schemas match the models (regenerate with `spbtrack schemas`)."""

from __future__ import annotations

from pathlib import Path

from services.cli import SERVICE_CONFIGS
from shared.schemas import all_schemas

REPO = Path(__file__).resolve().parents[2]


def test_schema_files_are_current() -> None:
    out = REPO / "docs" / "schemas"
    expected = all_schemas(SERVICE_CONFIGS)
    stale = [
        rel
        for rel, text in expected.items()
        if not (out / rel).is_file() or (out / rel).read_text(encoding="utf-8") != text
    ]
    assert not stale, f"stale or missing schema files (run `spbtrack schemas`): {stale}"
    extra = sorted(str(p.relative_to(out)) for p in out.rglob("*.json") if str(p.relative_to(out)) not in expected)
    assert not extra, f"schema files with no model behind them: {extra}"
