"""Config: YAML plus environment, unknown fields rejected, errors naming the field; example configs validate."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.cli import EXAMPLE_CONFIGS, SERVICE_CONFIGS
from services.router import RouterConfig
from shared.config import ConfigError, SiteConfig, TransportConfig, load_config, load_site

REPO = Path(__file__).resolve().parents[2]


def _config_class(command: str) -> type:
    module, _, name = SERVICE_CONFIGS[command].partition(":")
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


def test_yaml_then_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "router.yaml"
    f.write_text("listen: [tcp/127.0.0.1:7001]\nlog: {level: DEBUG}\n")
    cfg = load_config(RouterConfig, f)
    assert cfg.listen == ["tcp/127.0.0.1:7001"] and cfg.log.level == "DEBUG"
    monkeypatch.setenv("SPB_ROUTER__LOG__LEVEL", "ERROR")
    assert load_config(RouterConfig, f).log.level == "ERROR"
    with pytest.raises(ValidationError):
        cfg.listen = []  # type: ignore[misc]


def test_unknown_field_is_named(tmp_path: Path) -> None:
    f = tmp_path / "router.yaml"
    f.write_text("listen: [tcp/127.0.0.1:7001]\nlisten_port: 3\n")
    with pytest.raises(ConfigError, match="listen_port"):
        load_config(RouterConfig, f)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("site: hq\nsensors: [{id: s1, model: qt999, source: {kind: udp}}]\n", "sensors.0.model"),
        ("site: hq\nzones: [{id: z, polygon: [[0, 0], [0, 1], [1, 1]]}]\n", "counter-clockwise"),
        ("site: 'bad site'\n", "site"),
        ("site: hq\nlines: [{id: l1, a: [0, 0], b: [0, 0]}]\n", "must differ"),
        (
            "site: hq\nsensors: [{id: s1, model: qt128, source: {kind: pcap, path: a.pcap}, "
            "pose: {position_m: [0, 0, .nan]}}]\n",
            "finite",
        ),
        ("site: hq\ntimezone: Mars/Olympus\n", "time zone"),
        ("[1, 2]\n", "mapping"),
        ("site: hq\n  bad: [\n", "YAML"),
    ],
)
def test_bad_site_files_name_the_problem(tmp_path: Path, text: str, needle: str) -> None:
    f = tmp_path / "site.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_site(f)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_site(tmp_path / "nope.yaml")


def test_site_paths_resolve_against_the_file(tmp_path: Path) -> None:
    f = tmp_path / "site.yaml"
    f.write_text("site: hq\nsensors: [{id: s1, model: qt128, source: {kind: pcap, path: rec/a.pcap}}]\n")
    site = load_site(f)
    assert site.sensors[0].source.path == (tmp_path / "rec/a.pcap").resolve()  # type: ignore[union-attr]
    with pytest.raises(KeyError, match="s1"):
        site.sensor("s9")


def test_transport_endpoints_are_checked() -> None:
    with pytest.raises(ValueError, match="endpoint"):
        TransportConfig(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="router mode"):
        TransportConfig(mode="router", listen=[])


def test_example_site_configs_validate() -> None:
    files = sorted((REPO / "deploy" / "config").glob("site*.yaml"))
    assert files, "deploy/config must hold at least one example site config"
    for f in files:
        site = load_site(f)
        assert isinstance(site, SiteConfig) and site.sensors


def test_example_service_configs_validate() -> None:
    assert set(EXAMPLE_CONFIGS) == set(SERVICE_CONFIGS), "every service command needs an example config"
    for command, name in EXAMPLE_CONFIGS.items():
        f = REPO / "deploy" / "config" / name
        assert f.is_file(), f"deploy/config/{name} is missing"
        load_config(_config_class(command), f)
