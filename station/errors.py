"""Typed errors of the station.

This module is a leaf: it imports nothing from the project, so every package
(`station`, `drivers`, `procedures`, `sim_backend`) may raise these.

Every message says what went wrong *and what to do about it*.
"""

from __future__ import annotations


class StationError(Exception):
    """Base class of every error the station raises on purpose."""


class ConfigError(StationError):
    """A bench config (TOML) is malformed or invalid.

    `problems` lists every problem as ``"key.path: message"``; the message
    shows them all, one per line, under the file name.
    """

    def __init__(
        self, problems: list[str], source: str = "<config>", hint: str | None = None
    ) -> None:
        self.problems = list(problems)
        self.source = source
        is_config = source.endswith(".toml") or source == "<config>"
        what = f"config {source}" if is_config else source
        if hint is None:
            if is_config:
                hint = (
                    "Fix these keys (see docs/config.md) and run `station config check FILE` again."
                )
            else:
                hint = (
                    "Fix the parameters or options named above (`station procedures` lists them)."
                )
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid {what} ({len(self.problems)} problem(s)):\n{lines}\n{hint}")


class DeviceError(StationError):
    """Base of every error that comes from talking to a device.

    `device` names the device ("stage", "collimator", "camera") so an operator
    knows which cable or controller to look at.
    """

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")


class DeviceTimeout(DeviceError):
    """A device did not answer within its configured timeout (total wait, retries included)."""


class DeviceFault(DeviceError):
    """A device reported an error code of its own (e.g. a GCS error or a lamp fault)."""

    def __init__(self, device: str, code: int, meaning: str, hint: str = "") -> None:
        self.code = code
        self.meaning = meaning
        text = f"error {code}: {meaning}"
        if hint:
            text += f". {hint}"
        super().__init__(device, text)


class ProtocolError(DeviceError):
    """A reply was garbled, truncated or otherwise not what the protocol allows."""


class DeviceNotConnected(DeviceError):
    """An operation needed an open connection and there was none."""


class WindowOutsideSensor(DeviceError):
    """A camera window (region of interest) is empty or reaches outside the sensor."""


class ProcedureAborted(StationError):
    """A procedure was stopped by the operator (Ctrl-C, SIGTERM) or by a safety check."""


class AnalysisError(StationError):
    """The data cannot be analysed as asked (too few points, degenerate geometry...)."""


class StarNotFound(AnalysisError):
    """No star, or a star too close to the edge, in the window or region of interest."""


class SaturatedFrame(AnalysisError):
    """A star window holds saturated pixels; centroids from it would be biased."""


class RunFileError(StationError):
    """A run directory is missing, incomplete or not a run of this station."""


class BrowserMissing(StationError):
    """A step needs headless Chromium (the report's PDF, the browser tests) and it is absent."""


class RunFileDamaged(RunFileError):
    """A file of a run (or of a run export) is missing, truncated, altered or unreadable.

    `path` is the file, `problem` what is wrong with it, `run` the run folder (or export file)
    to verify. The message names the file and says what to do.
    """

    def __init__(self, path: object, problem: str, run: object | None = None) -> None:
        self.path = path
        self.problem = problem
        self.run = run if run is not None else path
        super().__init__(
            f"{path}: {problem}; run `station verify {self.run}` and restore the file from the "
            "run's export (`station export`) or a backup"
        )


class ResultsSchemaTooNew(RunFileError):
    """A results section states a ``schema_version`` newer than this station reads: the run was
    analysed by a newer station. `section` names it, `version` is what it states, `known` the
    newest this station reads."""

    def __init__(self, section: str, version: int, known: int) -> None:
        self.section = section
        self.version = version
        self.known = known
        super().__init__(
            f"results section {section!r} has schema_version {version}, newer than this station "
            f"reads ({known}): the run was written by a newer station; upgrade the station "
            "(`pip install --upgrade star-calibration-station`) to read it"
        )
