"""Register map: defaults, validation of config tables, codecs."""

from __future__ import annotations

import pytest

from drivers.collimator_registers import (
    RegisterMap,
    decode_string,
    decode_u32,
    encode_string,
    encode_u32,
    from_int16,
    to_int16,
)


def test_default_map_is_consistent_and_round_trips_through_a_dict():
    m = RegisterMap()
    assert m.problems() == []
    assert RegisterMap.from_dict(m.to_dict()) == m
    assert set(m.to_dict()) == set(RegisterMap.keys())


def test_from_dict_overrides_only_the_given_keys():
    m = RegisterMap.from_dict({"status_word": 100, "intensity_scale": 1, "word_order": "little"})
    assert (m.status_word, m.intensity_scale, m.word_order) == (100, 1.0, "little")
    assert isinstance(m.intensity_scale, float)
    assert m.intensity_setpoint == RegisterMap().intensity_setpoint


def test_unknown_key_names_the_key():
    with pytest.raises(ValueError, match="'intensity_set_point'"):
        RegisterMap.from_dict({"intensity_set_point": 3})


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"status_word": "zero"}, "status_word"),
        ({"status_word": True}, "status_word"),
        ({"intensity_scale": "1e-4"}, "intensity_scale"),
        ({"word_order": 1}, "word_order"),
    ],
)
def test_wrong_types_name_the_key(table, key):
    with pytest.raises(ValueError, match=key):
        RegisterMap.from_dict(table)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"word_order": "middle"}, "word_order"),
        ({"intensity_scale": 0.0}, "intensity_scale"),
        ({"temperature": 3}, "overlaps"),  # lamp_hours occupies 3 and 4
        ({"fault_reset": 0}, "overlaps"),
        ({"bit_ready": 4}, "distinct"),
        ({"bit_lamp_on": 16}, "bit_lamp_on"),
        ({"vendor": 65530}, "vendor"),
        ({"shutter_open_value": 0}, "shutter_open_value"),
    ],
)
def test_inconsistent_maps_are_refused(table, key):
    with pytest.raises(ValueError, match=key):
        RegisterMap.from_dict(table)


def test_identity_registers_can_be_disabled():
    m = RegisterMap.from_dict({"identity_length_regs": 0, "vendor": 0})
    assert "vendor" not in m.input_spans()


@pytest.mark.parametrize("value", [0, 1, 0xFFFF, 0x10000, 123456789, 0xFFFFFFFF])
@pytest.mark.parametrize("order", ["big", "little"])
def test_u32_round_trip(value, order):
    assert decode_u32(encode_u32(value, order), order) == value


def test_u32_word_order():
    assert encode_u32(0x12345678, "big") == [0x1234, 0x5678]
    assert encode_u32(0x12345678, "little") == [0x5678, 0x1234]
    with pytest.raises(ValueError):
        encode_u32(-1)


def test_int16_and_scaling():
    assert to_int16(from_int16(-405)) == -405
    m = RegisterMap()
    assert m.counts_to_temperature_c(m.temperature_c_to_counts(-12.3)) == pytest.approx(-12.3)
    assert m.regs_to_lamp_hours(m.lamp_hours_to_regs(9876.5)) == pytest.approx(9876.5)
    assert m.intensity_to_counts(0.5) == 5000
    with pytest.raises(ValueError, match="intensity_scale"):
        RegisterMap(intensity_scale=1e-6).intensity_to_counts(1.0)


def test_strings_and_status_word():
    assert decode_string(encode_string("COL-7", 4)) == "COL-7"
    with pytest.raises(ValueError):
        encode_string("too long for two", 2)
    m = RegisterMap(bit_ready=7, bit_warming_up=0)
    word = m.encode_status(ready=True, lamp_fault=True)
    assert word == (1 << 7) | (1 << m.bit_lamp_fault)
    flags = m.decode_status(word)
    assert flags["ready"] and flags["lamp_fault"] and not flags["warming_up"]
    with pytest.raises(ValueError, match="bogus"):
        m.encode_status(bogus=True)
