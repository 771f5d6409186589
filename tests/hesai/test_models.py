"""The sensor-model registry: one table that the decoder, the configs and the command lines take the names from."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from shared.config import SensorConfig
from shared.hesai import MODELS
from shared.hesai.calibration import load_angle_calibration, load_firetime_table
from shared.hesai.decoder import DecoderConfig, HesaiDecoder
from shared.hesai.models import detect_model, get_model


def test_every_registered_model_decodes_with_its_nominal_files() -> None:
    assert MODELS.names() == ["qt128", "qt64", "xt32"]
    for name in MODELS:
        spec = get_model(name)
        assert spec.name == name
        assert load_angle_calibration(name).n_channels == spec.n_channels
        if spec.firetime_file is not None:
            assert load_firetime_table(name, spec.n_channels).n_loops == spec.n_loops
        assert HesaiDecoder(DecoderConfig(model=name)).spec is spec
        header = bytes([0xEE, 0xFF, *spec.protocol]) + bytes(8)
        assert detect_model(header) == name


def test_unknown_model_names_list_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="qt128, qt64, xt32"):
        get_model("qt32")
    with pytest.raises(ValidationError, match="qt128, qt64, xt32"):
        DecoderConfig(model="pandar")
    with pytest.raises(ValidationError, match="qt128, qt64, xt32, kitti"):
        SensorConfig.model_validate({"id": "s1", "model": "QT128", "source": {"kind": "udp"}})
    assert SensorConfig.model_validate({"id": "s1", "model": "kitti", "source": {"kind": "udp"}}).model == "kitti"


def test_the_command_lines_offer_the_registered_models() -> None:
    from services.cli import build_parser

    for argv in (["decode", "x.pcap", "--out", "x.npz", "--model"], ["calibrate", "x.pcap", "--model"]):
        parser = build_parser(argv[0])
        for name in MODELS:
            assert parser.parse_args([*argv, name]).model == name
        with pytest.raises(SystemExit):
            parser.parse_args([*argv, "qt32"])
