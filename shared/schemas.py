"""JSON Schema files for integrators: one per message type and one per service config.

``spbtrack schemas`` (or :func:`write_schemas`) regenerates ``docs/schemas/``; a test fails when the committed
files differ from what the models produce. The service configs are named by the caller (the command line's
``SERVICE_CONFIGS`` table, ``{"command": "module:Class"}``): this module knows no service.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

from shared.config import SiteConfig
from shared.messages import MESSAGE_TYPES


def message_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schema of every message type, keyed by file name."""
    out = {}
    for name, cls in MESSAGE_TYPES.items():
        schema = cls.model_json_schema(mode="validation")
        schema["properties"]["type"] = {"const": name, "description": "Message type name on the wire"}
        schema.setdefault("required", []).append("type")
        out[f"messages/{name}.json"] = schema
    return out


def config_schemas(service_configs: dict[str, str]) -> dict[str, dict[str, Any]]:
    """JSON Schema of the site config and of each service config (``{"command": "module:Class"}``)."""
    out = {"config/site.json": SiteConfig.model_json_schema()}
    for command, target in sorted(service_configs.items()):
        module, _, cls_name = target.partition(":")
        cls = getattr(importlib.import_module(module), cls_name)
        out[f"config/{command}.json"] = cls.model_json_schema()
    return out


def render(schema: dict[str, Any]) -> str:
    """The canonical text of a schema file."""
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def all_schemas(service_configs: dict[str, str]) -> dict[str, str]:
    """Every schema file's relative path and text (messages, the site config and ``service_configs``)."""
    files = {**message_schemas(), **config_schemas(service_configs)}
    return {path: render(schema) for path, schema in files.items()}


def write_schemas(out_dir: Path, service_configs: dict[str, str]) -> list[Path]:
    """Write every schema under ``out_dir``; returns the written paths."""
    written = []
    for rel, text in all_schemas(service_configs).items():
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written
