"""The ``spbtrack`` command table: equal to what the command modules register, and ``--help`` imports none."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys

import pytest

from services import cli
from tests.conftest import REPO_ROOT


def _registered(module: str, eval_commands: bool) -> dict[str, str]:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    mod = importlib.import_module(module)
    (mod.register_eval if eval_commands else mod.register)(sub)
    return {a.dest: str(a.help) for a in sub._choices_actions}


def test_the_command_table_is_what_the_modules_register() -> None:
    for table, is_eval in ((cli.COMMANDS, False), (cli.EVAL_COMMANDS, True)):
        modules = dict.fromkeys(module for module, _ in table.values())
        registered: dict[str, tuple[str, str]] = {}
        for module in modules:
            for name, help_text in _registered(module, is_eval).items():
                registered[name] = (module, help_text)
        assert registered == table


def test_every_command_of_the_full_parser_has_a_handler() -> None:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"eval", *cli.COMMANDS}
    for name, p in sub.choices.items():
        assert p.get_default("func") is not None, name


def _imported_after(argv: list[str]) -> tuple[int, set[str]]:
    code = (
        "import json, sys\n"
        "from services import cli\n"
        f"try:\n    rc = cli.main({argv!r})\nexcept SystemExit as exc:\n    rc = exc.code\n"
        "print(json.dumps([rc, sorted(sys.modules)]))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT, check=True
    )
    rc, modules = json.loads(out.stdout.strip().splitlines()[-1])
    return int(rc or 0), set(modules)


def test_help_imports_no_command_module_and_a_command_imports_only_its_own() -> None:
    rc, modules = _imported_after(["--help"])
    assert rc == 0
    heavy = {"numpy", "scipy", "torch", "zenoh", "pydantic", "prometheus_client"}
    assert not heavy & modules, heavy & modules
    assert not {m for m in cli.COMMAND_MODULES + cli.EVAL_MODULES if m in modules}
    rc, modules = _imported_after(["mqtt", "--help"])
    assert rc == 0 and "services.mqtt.cli" in modules
    assert not heavy & modules, heavy & modules  # the command's own heavy imports wait for its handler


#: Modules too heavy for ``spbtrack <command> --help`` (each costs tenths of a second of CPU or more to import).
HEAVY_MODULES = frozenset({"numpy", "scipy", "torch", "zenoh", "prometheus_client", "pydantic"})


@pytest.mark.parametrize(
    "argv",
    [
        pytest.param(argv, id="-".join(argv))
        for argv in [[name] for name in cli.COMMANDS] + [["eval", name] for name in cli.EVAL_COMMANDS]
    ],
)
def test_command_help_imports_no_heavy_module(argv: list[str]) -> None:
    """``spbtrack <command> --help`` builds the command's parser without its handler's heavy imports."""
    rc, modules = _imported_after([*argv, "--help"])
    assert rc == 0
    module = (cli.EVAL_COMMANDS if argv[0] == "eval" else cli.COMMANDS)[argv[-1]][0]
    assert module in modules  # the command's own parser was built (not the table's one-line stub)
    heavy = sorted(HEAVY_MODULES & modules)
    assert not heavy, heavy


def test_the_decode_presets_listed_by_the_command_are_the_decoders() -> None:
    from services.ingestor import cli as ingest_cli
    from services.ingestor.profiles import PROFILES

    assert ingest_cli.PROFILE_NAMES == PROFILES


def test_the_kitti_evaluation_choices_listed_by_its_parser_are_the_evaluations() -> None:
    from services.tracker.kitti import parser
    from services.tracker.kitti.run import DEFAULT_IMAGE_WH
    from shared.kitti.track_eval import EVALUATORS

    assert parser.EVALUATOR_NAMES == EVALUATORS
    assert parser.IMAGE_WH == DEFAULT_IMAGE_WH


def test_the_scenes_listed_by_simulate_are_the_simulators() -> None:
    from services.simulator import cli as simulate_cli
    from shared.sim.scenes import SCENES

    assert tuple(sorted(SCENES)) == simulate_cli.SCENE_NAMES


def _env_after(argv: list[str], env: dict[str, str]) -> dict[str, str]:
    """The thread-pool variables in a fresh process after ``spbtrack <argv>`` (with ``env`` as its environment)."""
    code = (
        "import json, os\n"
        "from services import cli\n"
        f"try:\n    cli.main({argv!r})\nexcept SystemExit:\n    pass\n"
        "print(json.dumps({k: os.environ.get(k) for k in cli.THREAD_POOL_VARS}))\n"
    )
    base = {k: v for k, v in os.environ.items() if k not in cli.THREAD_POOL_VARS and k != "SPBTRACK_THREADS"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
        check=True,
        env={**base, **env},
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def test_service_commands_cap_the_math_thread_pools_unless_the_user_set_them() -> None:
    for command in ("detect", "ingest", "track", "count", "router"):
        assert set(_env_after([command, "--help"], {}).values()) == {"1"}, command
    got = _env_after(["detect", "--help"], {"OMP_NUM_THREADS": "3", "SPBTRACK_THREADS": "2"})
    assert got["OMP_NUM_THREADS"] == "3"  # the user's own setting wins
    assert got["OPENBLAS_NUM_THREADS"] == "2"  # SPBTRACK_THREADS sizes the rest
    # Tools and evaluations keep the libraries' own sizing (they run alone and may use every core).
    assert set(_env_after(["simulate", "--help"], {}).values()) == {None}
