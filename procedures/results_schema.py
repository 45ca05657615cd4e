"""The schema version every results section carries (docs/run-format.md, "Schema versions of
the results sections").

Each procedure's results dataclass writes ``schema_version`` (`SCHEMA_KEY`) into the section it
writes and reads it back through `schema_version`: a section without one (the runs analysed
before the key was written) is version 1; one newer than the procedure's reader knows is refused
with `ResultsSchemaTooNew` (upgrade the station); one that is not a positive whole number is a
damaged section.
"""

from __future__ import annotations

from typing import Any

from station.errors import ResultsSchemaTooNew, RunFileError

SCHEMA_KEY = "schema_version"
UNVERSIONED = 1  # the version of a section written before the key was


def schema_version(section: str, data: Any, known: int) -> int:
    """The schema version results section `data` (of procedure `section`) states.

    Parameters
    ----------
    section : str
        The section's name (``scurve``, ...), for the error message.
    data : Any
        The stored section; not a JSON object, or one without the key: `UNVERSIONED`.
    known : int
        The newest version the caller reads.

    Returns
    -------
    int
        The version, 1 <= version <= `known`.

    Raises
    ------
    ResultsSchemaTooNew
        The section is newer than `known`.
    RunFileError
        The key holds something other than a positive whole number.
    """
    value = data.get(SCHEMA_KEY, UNVERSIONED) if isinstance(data, dict) else UNVERSIONED
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise RunFileError(
            f"results section {section!r}: {SCHEMA_KEY} {value!r} is not a schema version (a "
            "positive whole number); the section was altered: rerun `station analyze RUN`"
        )
    if value > known:
        raise ResultsSchemaTooNew(section, value, known)
    return value
