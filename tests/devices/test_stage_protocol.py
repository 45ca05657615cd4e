"""GCS 2.0 framing and parsing (drivers/gcs_protocol.py), no I/O."""

from __future__ import annotations

import pytest

from drivers import gcs_protocol as gcs


@pytest.mark.parametrize(
    ("buffer", "end"),
    [
        (b"", None),
        (b"0", None),
        (b"0\n", 2),
        (b"X=1 \n", None),
        (b"X=1 \nY=2\n", 9),
        (b"X=1 \nY=2\nERR", 9),
        (b"\xb1\n", 2),
        (b"\n", 1),
    ],
)
def test_reply_end_finds_first_lf_not_after_space(buffer: bytes, end: int | None) -> None:
    assert gcs.reply_end(buffer) == end


def test_split_reply_removes_continuations() -> None:
    assert gcs.split_reply(b"X=1.0 \nY=-2.5 \nZ=3\n") == ["X=1.0", "Y=-2.5", "Z=3"]
    assert gcs.split_reply(b"(c)2026 PI, C-887\n") == ["(c)2026 PI, C-887"]


@pytest.mark.parametrize(
    "raw",
    [b"X=1.0", b"X=\xd8\n", b"X=1\x13\n", b"X=1\nY=2\n"],
    ids=["no-final-lf", "non-ascii", "control-char", "missing-continuation-space"],
)
def test_split_reply_rejects_bad_framing(raw: bytes) -> None:
    with pytest.raises(gcs.ReplyFormatError):
        gcs.split_reply(raw)


def test_parse_axis_values_wants_exactly_the_requested_axes() -> None:
    assert gcs.parse_axis_values(["Y=2", "X=1"], ["X", "Y"]) == {"X": "1", "Y": "2"}
    for lines in (["X=1"], ["X=1", "Y=2", "Z=3"], ["X=1", "X=2"], ["X1", "Y=2"], ["X=", "Y=2"]):
        with pytest.raises(gcs.ReplyFormatError):
            gcs.parse_axis_values(lines, ["X", "Y"])


def test_value_parsers() -> None:
    assert gcs.parse_float("-2.5e-3") == -2.5e-3
    assert gcs.parse_int(" -1024") == -1024
    assert gcs.parse_flag("1") is True and gcs.parse_flag("0") is False
    assert gcs.parse_hex_mask("3F") == 63 and gcs.parse_hex_mask("0x5") == 5
    assert gcs.parse_ready(b"\xb1\n") is True and gcs.parse_ready(b"\xb0\n") is False
    for bad in (lambda: gcs.parse_float("nan"), lambda: gcs.parse_float("1.0.0")):
        with pytest.raises(gcs.ReplyFormatError):
            bad()
    for text in ("2", "", "true"):
        with pytest.raises(gcs.ReplyFormatError):
            gcs.parse_flag(text)
    for text in ("", "0x", "G1"):
        with pytest.raises(gcs.ReplyFormatError):
            gcs.parse_hex_mask(text)
    with pytest.raises(gcs.ReplyFormatError):
        gcs.parse_ready(b"1\n")


def test_command_formatting() -> None:
    assert gcs.format_float(1.5) == "1.5"
    assert gcs.format_float(-0.0001) == "-0.0001"
    assert gcs.format_float(2.0) == "2.0"
    assert gcs.format_float(-1e-12) == "0.0"
    assert gcs.format_command("MOV", {"X": 1.5, "U": -0.25}) == "MOV X 1.5 U -0.25"
    assert gcs.format_command("SVO", {"X": True, "Y": False}) == "SVO X 1 Y 0"
    assert gcs.format_command("POS?", ["X", "Y"]) == "POS? X Y"
    assert gcs.encode_command("ERR?") == b"ERR?\n"
    with pytest.raises(ValueError):
        gcs.encode_command("MOV X 1\nHLT")
    with pytest.raises(ValueError):
        gcs.format_float(float("inf"))


def test_error_table_holds_pi_codes_and_hints() -> None:
    assert gcs.error_meaning(5).startswith("Unallowed move attempted on unreferenced axis")
    assert gcs.error_meaning(7) == "Position out of limits"
    assert gcs.error_meaning(10) == "Controller was stopped by command"
    assert gcs.error_meaning(15) == "Invalid axis identifier"
    assert gcs.error_meaning(17) == "Parameter out of range"
    assert gcs.error_meaning(24) == "Incorrect number of parameters"
    assert "Unknown GCS error code 4242" in gcs.error_meaning(4242)
    assert "reference" in gcs.error_hint(5).lower()
    assert gcs.error_hint(99999)


def test_escape_bytes_for_transcripts() -> None:
    assert gcs.escape_bytes(b"X=1 \nY=2\n") == "X=1 \\nY=2\\n"
    assert gcs.escape_bytes(b"\x07\xb1\n\\") == "\\x07\\xb1\\n\\\\"
