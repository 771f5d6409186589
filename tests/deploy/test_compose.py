"""``docker-compose.yml``, the Dockerfile and Prometheus config agree with the code (Docker cannot run here).

Every service's command must be a real ``spbtrack`` subcommand that accepts its arguments; every mounted config
must validate against the command's config class with the container's environment applied; metrics must bind all
interfaces inside containers on the port Prometheus scrapes; certificates mounted for a service must carry the
common name the router's access control grants that service's keys.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
from pathlib import Path, PurePosixPath
from typing import Any

import json5
import pytest
import yaml
from pydantic import BaseModel

from services import cli
from shared.config import ConfigError, TransportConfig, load_config

REPO_ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
DOCKERFILE = REPO_ROOT / "Dockerfile"
ROUTER_JSON5 = REPO_ROOT / "deploy" / "zenoh" / "router.json5"


def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
    assert isinstance(data, dict) and isinstance(data.get("services"), dict)
    return data


def spbtrack_services() -> dict[str, dict[str, Any]]:
    """Compose services that run our image (their command starts with ``spbtrack``)."""
    out = {}
    for name, svc in compose()["services"].items():
        command = svc.get("command")
        if isinstance(command, list) and command and command[0] == "spbtrack":
            out[name] = svc
    return out


SERVICES = sorted(spbtrack_services())


def subcommands() -> dict[str, argparse.ArgumentParser]:
    """``spbtrack``'s top-level subcommands, from the real parser."""
    parser = cli.build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("spbtrack has no subcommands")


def bind_mounts(svc: dict[str, Any]) -> list[tuple[Path, PurePosixPath]]:
    """``(host path, container path)`` of the service's bind mounts (named volumes left out)."""
    mounts = []
    for vol in svc.get("volumes", []):
        assert isinstance(vol, str), f"use the short volume syntax: {vol!r}"
        parts = vol.split(":")
        if parts[0].startswith("./"):
            mounts.append(((REPO_ROOT / parts[0]).resolve(), PurePosixPath(parts[1])))
    return mounts


def host_path(svc: dict[str, Any], container_path: str) -> Path | None:
    """The repo file that a container path is mounted from (longest mount prefix), or None."""
    target = PurePosixPath(container_path)
    best: tuple[int, Path] | None = None
    for host, mount in bind_mounts(svc):
        if target == mount or mount in target.parents:
            depth = len(mount.parts)
            if best is None or depth > best[0]:
                best = (depth, host / target.relative_to(mount))
    return best[1] if best else None


def config_class(command: str) -> type[BaseModel]:
    """The config class ``services.cli.SERVICE_CONFIGS`` names for a command."""
    assert command in cli.SERVICE_CONFIGS, f"services.cli.SERVICE_CONFIGS has no config class for {command!r}"
    ref: Any = cli.SERVICE_CONFIGS[command]
    if isinstance(ref, str):
        module, _, name = ref.partition(":")
        ref = getattr(importlib.import_module(module), name)
    assert isinstance(ref, type) and issubclass(ref, BaseModel)
    return ref


def option(command: list[str], flag: str) -> str:
    assert flag in command, f"{command} has no {flag}"
    return command[command.index(flag) + 1]


def environment(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment", {})
    assert isinstance(env, dict), "use the mapping form of 'environment'"
    return {str(k): str(v) for k, v in env.items()}


def env_prefix(cls: type[BaseModel]) -> str:
    prefix = cls.model_config.get("env_prefix")
    assert isinstance(prefix, str) and prefix, f"{cls.__name__} has no env_prefix"
    return prefix


def field_path_exists(cls: type[BaseModel], path: list[str]) -> bool:
    """Whether ``path`` (lower-case field names) leads to a field of ``cls`` through nested models."""
    field = cls.model_fields.get(path[0])
    if field is None:
        return False
    if len(path) == 1:
        return True
    candidates = [field.annotation, *getattr(field.annotation, "__args__", ())]
    return any(isinstance(c, type) and issubclass(c, BaseModel) and field_path_exists(c, path[1:]) for c in candidates)


def load_service_config(name: str, monkeypatch: pytest.MonkeyPatch) -> BaseModel:
    """The service's mounted config, loaded by its class with exactly the container's ``SPB_*`` environment."""
    svc = spbtrack_services()[name]
    command = svc["command"]
    cls = config_class(command[1])
    path = host_path(svc, option(command, "--config"))
    assert path is not None, f"{name}: --config is not under a bind mount"
    assert path.is_file(), f"{name}: mounted config {path.relative_to(REPO_ROOT)} does not exist"
    for key in [k for k in os.environ if k.startswith("SPB_")]:
        monkeypatch.delenv(key)
    for key, value in environment(svc).items():
        monkeypatch.setenv(key, value)
    try:
        return load_config(cls, path)  # type: ignore[type-var]
    except ConfigError as exc:
        pytest.fail(f"{name}: {exc}")


def test_compose_runs_the_router_prometheus_and_our_services() -> None:
    names = set(compose()["services"])
    assert {"zenoh-router", "prometheus"} <= names
    assert SERVICES, "no spbtrack service in docker-compose.yml"


def test_every_long_running_service_is_deployed_with_its_example_config() -> None:
    """Each service command of ``services.cli.SERVICE_CONFIGS`` runs in compose (the embedded router aside,
    production uses the eclipse/zenoh router), with the example config ``EXAMPLE_CONFIGS`` names for it."""
    deployed = {svc["command"][1]: svc["command"] for svc in spbtrack_services().values()}
    assert set(deployed) == set(cli.SERVICE_CONFIGS) - {"router"}
    for command, argv in deployed.items():
        assert PurePosixPath(option(argv, "--config")).name == cli.EXAMPLE_CONFIGS[command], command


@pytest.mark.parametrize("name", SERVICES)
def test_service_command_is_a_real_spbtrack_command(name: str) -> None:
    command = spbtrack_services()[name]["command"]
    choices = subcommands()
    assert command[1] in choices, f"{name}: 'spbtrack {command[1]}' does not exist; commands: {sorted(choices)}"
    try:
        args = cli.build_parser().parse_args(command[1:])
    except SystemExit as exc:
        pytest.fail(f"{name}: spbtrack rejects the arguments {command[1:]} (exit {exc.code})")
    assert callable(getattr(args, "func", None)), f"{name}: 'spbtrack {command[1]}' has no handler"


@pytest.mark.parametrize("name", SERVICES)
def test_mounted_config_validates_with_the_container_environment(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    svc = spbtrack_services()[name]
    cls = config_class(svc["command"][1])
    prefix = env_prefix(cls)
    for key in environment(svc):
        assert key.startswith(prefix), f"{name}: {key} does not start with {cls.__name__}'s prefix {prefix}"
        path = key[len(prefix) :].lower().split("__")
        assert field_path_exists(cls, path), f"{name}: {key} names no field of {cls.__name__}"
    cfg = load_service_config(name, monkeypatch)
    # Every input file the config names inside the mounted config folder exists in the repo.
    for value in _paths(cfg):
        mounted = host_path(svc, str(value))
        if mounted is not None and str(value).startswith("/etc/spbtrack/"):
            assert mounted.exists(), f"{name}: {value} -> {mounted} does not exist"


def _paths(obj: Any) -> list[Path]:
    if isinstance(obj, Path):
        return [obj]
    if isinstance(obj, BaseModel):
        return [p for v in obj.__dict__.values() for p in _paths(v)]
    if isinstance(obj, list | tuple):
        return [p for v in obj for p in _paths(v)]
    if isinstance(obj, dict):
        return [p for v in obj.values() for p in _paths(v)]
    return []


def prometheus_targets() -> dict[str, set[tuple[str, int]]]:
    """``job_name -> {(host, port)}`` from ``deploy/prometheus/prometheus.yml``."""
    prom = yaml.safe_load((REPO_ROOT / "deploy" / "prometheus" / "prometheus.yml").read_text(encoding="utf-8"))
    out: dict[str, set[tuple[str, int]]] = {}
    for job in prom["scrape_configs"]:
        targets = out.setdefault(job["job_name"], set())
        for sc in job.get("static_configs", []):
            for t in sc["targets"]:
                host, _, port = t.rpartition(":")
                targets.add((host, int(port)))
        for dns in job.get("dns_sd_configs", []):
            assert dns.get("type", "SRV") == "A"
            for host in dns["names"]:
                targets.add((host, int(dns["port"])))
    return out


@pytest.mark.parametrize("name", SERVICES)
def test_metrics_bind_all_interfaces_on_the_port_prometheus_scrapes(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg: Any = load_service_config(name, monkeypatch)
    assert cfg.metrics.enabled
    assert cfg.metrics.host == "0.0.0.0", f"{name}: metrics must bind 0.0.0.0 inside the container"
    assert prometheus_targets().get(name) == {(name, cfg.metrics.port)}, f"{name}: Prometheus scrapes elsewhere"
    # The metrics port is for Prometheus on the compose network, not published on the host.
    published = [str(p) for p in spbtrack_services()[name].get("ports", [])]
    assert not any(re.search(rf"(^|:){cfg.metrics.port}(/tcp)?$", p) for p in published), published


@pytest.mark.parametrize("name", SERVICES)
def test_service_connects_to_the_router_over_tls_with_its_own_certificate(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = spbtrack_services()[name]
    cfg: Any = load_service_config(name, monkeypatch)
    transport: TransportConfig = cfg.transport
    router = compose()["services"]["zenoh-router"]
    router_port = int(json5.loads(ROUTER_JSON5.read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1])
    assert transport.mode == "client"
    assert transport.connect == [f"tls/zenoh-router:{router_port}"]
    assert any(str(p).endswith(f":{router_port}") for p in router.get("ports", [])), "router port not published"
    assert transport.tls_root_ca and transport.tls_cert and transport.tls_key
    mounted = {str(c): h for h, c in bind_mounts(svc)}
    for path in (transport.tls_root_ca, transport.tls_cert, transport.tls_key):
        assert str(path) in mounted, f"{name}: {path} is not mounted"
    # The certificate's common name (the file stem, as make-certs.py names it) is a subject of the router's ACL
    # whose id is this service's name: the router grants it exactly this service's keys.
    cert_stem = mounted[str(transport.tls_cert)].name.removesuffix(".pem")
    assert mounted[str(transport.tls_key)].name == f"{cert_stem}-key.pem"
    subjects = {
        cn: s["id"]
        for s in json5.loads(ROUTER_JSON5.read_text())["access_control"]["subjects"]
        for cn in s["cert_common_names"]
    }
    assert subjects.get(cert_stem) == name, f"{name} mounts the certificate of {subjects.get(cert_stem)!r}"


def test_tcp_ports_of_our_services_are_published_on_loopback_only() -> None:
    """Web pages and APIs reach the host only on 127.0.0.1; only sensor UDP streams arrive on every interface."""
    for name, svc in spbtrack_services().items():
        for port in svc.get("ports", []):
            spec = str(port)
            if spec.endswith("/udp"):
                continue
            assert spec.startswith("127.0.0.1:"), f"{name} publishes {spec} on every interface"


def test_router_service_runs_the_production_config_with_its_certificates() -> None:
    router = compose()["services"]["zenoh-router"]
    assert str(router["image"]).startswith("eclipse/zenoh:")
    config_in_container = option(router["command"], "-c")
    mounted = host_path(router, config_in_container)
    assert mounted == ROUTER_JSON5.resolve()
    tls = json5.loads(ROUTER_JSON5.read_text())["transport"]["link"]["tls"]
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        host = host_path(router, tls[key])
        assert host is not None, f"router.json5 {key} {tls[key]} is not mounted"
        assert host.parent == (REPO_ROOT / "deploy" / "certs" / "out").resolve()


def test_prometheus_loads_our_config_and_existing_rule_files() -> None:
    prom_svc = compose()["services"]["prometheus"]
    config_path = next(a.split("=", 1)[1] for a in prom_svc["command"] if a.startswith("--config.file="))
    mounted = host_path(prom_svc, config_path)
    assert mounted == (REPO_ROOT / "deploy" / "prometheus" / "prometheus.yml").resolve()
    prom = yaml.safe_load(mounted.read_text(encoding="utf-8"))
    assert prom["rule_files"], "no rule_files"
    for rule_file in prom["rule_files"]:
        path = mounted.parent / rule_file
        assert path.is_file(), f"rule file {rule_file} does not exist next to prometheus.yml"
        rules = yaml.safe_load(path.read_text(encoding="utf-8"))
        assert rules["groups"] and all(g["rules"] for g in rules["groups"])
    jobs = prometheus_targets()
    assert set(SERVICES) <= set(jobs), f"services without a scrape job: {set(SERVICES) - set(jobs)}"


def test_detector_workers_are_scaled_by_replicas() -> None:
    detector = compose()["services"].get("detector")
    if detector is None:
        pytest.skip("no detector service in docker-compose.yml")
    assert int(detector["deploy"]["replicas"]) >= 2
    assert "container_name" not in detector  # a fixed name would stop scaling
    assert not detector.get("ports"), "published ports would clash between replicas"


def test_dockerfile_is_one_non_root_image_with_pinned_cpu_torch() -> None:
    text = DOCKERFILE.read_text(encoding="utf-8")
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert "TORCH_VERSION=2.13.0" in text and "torch==${TORCH_VERSION}" in text
    assert re.search(r"^RUN pip install \. ", text, re.M)
    for name, svc in spbtrack_services().items():
        assert svc.get("build") == "." and str(svc.get("image", "")).startswith("spbtrack"), name
