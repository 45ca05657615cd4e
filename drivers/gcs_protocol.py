"""PI General Command Set (GCS 2.0) framing, parsing and error codes.

Pure functions, no I/O. The wire format (see docs/devices-stage.md):

- A command is ASCII text ended by one LF (``b"POS? X Y\\n"``). The single-byte commands
  (``#5`` = 0x05 motion status, ``#7`` = 0x07 controller ready, ``#24`` = 0x18 stop) are
  sent as that one byte, without LF.
- A reply is one or more lines; every line but the last ends with a space before its LF
  (``b"X=1.0000000 \\nY=2.0000000\\n"``). A reply therefore ends at the first LF that is
  not preceded by a space.
- Set commands do not reply; the host asks ``ERR?`` (an integer, 0 = no error) after each.

Parsing errors raise `ReplyFormatError` (a `ValueError`); the driver turns them into
`station.errors.ProtocolError` with the device name and what to do.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

LF = b"\n"
MOTION_STATUS = 0x05  # "#5": hex bit mask of the moving axes
CONTROLLER_READY = 0x07  # "#7": 0xB1 ready, 0xB0 busy (e.g. referencing)
STOP_ALL = 0x18  # "#24": like STP
READY_BYTE = 0xB1
BUSY_BYTE = 0xB0


class ReplyFormatError(ValueError):
    """A reply does not follow the GCS framing or the format the query expects."""


# Controller error codes (PI GCS 2.0 "PI_CNTR_*", read with ERR?) and the host-side codes
# of PI's GCS library (negative). Meanings are PI's texts.
GCS_ERRORS: dict[int, str] = {
    0: "No error",
    1: "Parameter syntax error",
    2: "Unknown command",
    3: "Command length out of limits or command buffer overrun",
    4: "Error while scanning",
    5: "Unallowed move attempted on unreferenced axis, or move attempted with servo off",
    6: "Parameter for SGA not valid",
    7: "Position out of limits",
    8: "Velocity out of limits",
    9: "Attempt to set pivot point while U,V and W not all 0",
    10: "Controller was stopped by command",
    11: "Parameter for SST or for one of the embedded scan algorithms out of range",
    12: "Invalid axis combination for fast scan",
    13: "Parameter for NAV out of range",
    14: "Invalid analog channel",
    15: "Invalid axis identifier",
    16: "Invalid stage name",
    17: "Parameter out of range",
    18: "Invalid macro name",
    19: "Error while recording macro",
    20: "Macro not found",
    21: "Axis has no brake",
    22: "Axis identifier specified more than once",
    23: "Illegal axis",
    24: "Incorrect number of parameters",
    25: "Invalid floating point number",
    26: "Parameter missing",
    27: "Soft limit out of range",
    31: "Axis has no reference sensor",
    34: "Command not allowed for selected stage(s)",
    45: "Referencing failed",
    51: "Selected axis is controlled by joystick",
    52: "Controller detected communication error",
    53: "MOV! motion still in progress",
    54: "Unknown parameter",
    60: "Protected Param: current Command Level (CCL) too low",
    63: "Initialization still in progress",
    76: "Interface buffer did overrun and command couldn't be received correctly",
    84: "Motor is off",
    89: "Command not allowed in current motion mode",
    91: "Move not possible, would cause collision",
    93: "This command is not allowed while the affected axis or its master is in motion",
    200: "No stage connected to axis",
    1024: "Motion error: position error too large, servo is switched off automatically",
    -1001: "Unknown axis identifier",
    -1004: "Controller sent unexpected response",
    -1008: "Controller is busy with some lengthy operation (e.g. reference move)",
    -1015: "One or more arguments given to function is invalid",
    -1024: "Motion error: position error too large, servo is switched off automatically",
    -1046: "Not all axes could be referenced",
    -1082: "Timeout Error. Some lengthy operation did not finish within expected time",
}

_HINTS: dict[int, str] = {
    1: "The station sent a malformed command: report this as a driver bug with the transcript",
    2: "The controller does not know this command: check the controller model and firmware",
    3: "Send shorter commands (fewer axes per command)",
    5: "Switch the servo on (SVO) and reference the stage (FRF) before moving",
    7: "Choose a target inside the soft limits (NLM?/PLM?) or change the limits in the config",
    8: "Choose a velocity inside the controller's range",
    10: "Motion was stopped by HLT/STP; command the move again once it is safe",
    15: "Use only the axes the controller has (X, Y, Z, U, V, W); check `stage.axes` in the config",
    17: "A value is out of the controller's range: check the command's parameters",
    22: "Name each axis once per command",
    23: "Use only the axes the controller has",
    24: "The command has the wrong number of parameters: report this as a driver bug",
    25: "A number was not understood: report this as a driver bug with the transcript",
    26: "A parameter is missing: report this as a driver bug with the transcript",
    45: "Referencing failed: check for obstructions and the cables, then reference again",
    53: "Wait until the motion is finished",
    63: "Wait until the controller has finished its start-up, then retry",
    91: "The move would collide: check the workspace and the pivot point",
    93: "Wait until the motion is finished",
    1024: "Check for an obstruction or overload, then switch the servo on and reference again",
    -1024: "Check for an obstruction or overload, then switch the servo on and reference again",
}


def error_meaning(code: int) -> str:
    """PI's text for GCS error `code`."""
    return GCS_ERRORS.get(code, f"Unknown GCS error code {code} (see the controller manual)")


def error_hint(code: int) -> str:
    """What the operator should do about GCS error `code` (may be generic)."""
    return _HINTS.get(code, "See the controller manual for this error code")


# --------------------------------------------------------------------- encoding


def format_float(value: float) -> str:
    """A GCS float parameter: fixed point, 7 decimals, trailing zeros dropped ("1.5", "-0.0001")."""
    if not math.isfinite(value):
        raise ValueError(f"GCS parameters must be finite numbers, got {value!r}")
    text = f"{value:.7f}".rstrip("0")
    if text.endswith("."):
        text += "0"
    return "0.0" if text in ("-0.0", "0.0") else text


def format_command(name: str, args: Mapping[str, float | int | bool] | Iterable[str] = ()) -> str:
    """``"MOV X 1.0 Y 2.0"`` from a name and {axis: value}; ``"POS? X Y"`` from axis names."""
    parts = [name]
    if isinstance(args, Mapping):
        for axis, value in args.items():
            if isinstance(value, bool):
                parts += [axis, "1" if value else "0"]
            elif isinstance(value, int):
                parts += [axis, str(value)]
            else:
                parts += [axis, format_float(float(value))]
    else:
        parts += list(args)
    return " ".join(parts)


def encode_command(command: str) -> bytes:
    """Bytes of a line command: ASCII, ended by one LF."""
    if "\n" in command or "\r" in command:
        raise ValueError(f"a GCS command holds no line break: {command!r}")
    try:
        return command.encode("ascii") + LF
    except UnicodeEncodeError as error:
        raise ValueError(f"a GCS command is ASCII only: {command!r}") from error


# --------------------------------------------------------------------- framing


def reply_end(buffer: bytes | bytearray) -> int | None:
    """Index just past the end of the first complete reply in `buffer`, or None if incomplete.

    A reply ends at the first LF whose previous byte is not a space.
    """
    start = 0
    while True:
        index = buffer.find(LF, start)
        if index < 0:
            return None
        if index == 0 or buffer[index - 1] != 0x20:
            return index + 1
        start = index + 1


def split_reply(raw: bytes) -> list[str]:
    """Lines of one complete reply, continuation spaces and LFs removed.

    Raises `ReplyFormatError` for non-ASCII or control bytes, or a broken framing.
    """
    if not raw.endswith(LF):
        raise ReplyFormatError("reply is not ended by LF (truncated)")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as error:
        raise ReplyFormatError("reply holds non-ASCII bytes (garbled line?)") from error
    lines = text[:-1].split("\n")
    for index, line in enumerate(lines):
        last = index == len(lines) - 1
        if not last and not line.endswith(" "):
            raise ReplyFormatError("a reply line before the last is not ended by ' \\n'")
        if not line.isprintable():
            raise ReplyFormatError("reply holds control characters (garbled line?)")
    return [line.rstrip(" ") for line in lines]


# --------------------------------------------------------------------- values


def parse_float(text: str) -> float:
    """A GCS float ("1.5", "-2e-3"); finite only."""
    try:
        value = float(text)
    except ValueError as error:
        raise ReplyFormatError(f"not a number: {text!r}") from error
    if not math.isfinite(value):
        raise ReplyFormatError(f"not a finite number: {text!r}")
    return value


def parse_int(text: str) -> int:
    """A decimal integer ("0", "-1024")."""
    try:
        return int(text.strip())
    except ValueError as error:
        raise ReplyFormatError(f"not an integer: {text!r}") from error


def parse_flag(text: str) -> bool:
    """A GCS boolean: "1" or "0"."""
    if text == "1":
        return True
    if text == "0":
        return False
    raise ReplyFormatError(f"not a 0/1 flag: {text!r}")


def parse_hex_mask(text: str) -> int:
    """The hex bit mask of ``#5`` ("0", "3F", "0x3F")."""
    body = text.strip()
    if body[:2].lower() == "0x":
        body = body[2:]
    if not body or any(c not in "0123456789abcdefABCDEF" for c in body):
        raise ReplyFormatError(f"not a hexadecimal mask: {text!r}")
    return int(body, 16)


def parse_single(lines: list[str]) -> str:
    """The only line of a single-line reply."""
    if len(lines) != 1:
        raise ReplyFormatError(f"expected a one-line reply, got {len(lines)} lines")
    return lines[0]


def parse_axis_values(lines: list[str], axes: Iterable[str]) -> dict[str, str]:
    """{axis: text} from ``"AXIS=value"`` lines; exactly the requested `axes`, each once."""
    wanted = list(axes)
    values: dict[str, str] = {}
    for line in lines:
        key, sep, value = line.partition("=")
        if not sep or not key or not value:
            raise ReplyFormatError(f"expected 'AXIS=value', got {line!r}")
        if key in values:
            raise ReplyFormatError(f"axis {key!r} answered twice")
        values[key] = value
    if sorted(values) != sorted(wanted):
        raise ReplyFormatError(f"reply answers axes {list(values)}, asked for {wanted}")
    return {axis: values[axis] for axis in wanted}


def parse_ready(raw: bytes) -> bool:
    """The reply of ``#7``: 0xB1 LF (ready) or 0xB0 LF (busy)."""
    if raw == bytes([READY_BYTE]) + LF:
        return True
    if raw == bytes([BUSY_BYTE]) + LF:
        return False
    raise ReplyFormatError(f"expected 0xB1 or 0xB0 to #7, got {raw!r}")


def escape_bytes(data: bytes) -> str:
    """Bytes as one printable transcript line: LF as ``\\n``, other non-printables as ``\\xNN``."""
    out = []
    for byte in data:
        if byte == 0x0A:
            out.append("\\n")
        elif byte == 0x5C:
            out.append("\\\\")
        elif 0x20 <= byte < 0x7F:
            out.append(chr(byte))
        else:
            out.append(f"\\x{byte:02x}")
    return "".join(out)
