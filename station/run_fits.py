"""The one-file FITS run (`station export RUN --format fits-run`): a primary HDU with the run
header and one image HDU per step (``uint16 [frame, row, col]`` cube) whose header cards hold
the pose, exposure, window, times and collimator state, for astronomy tools (astropy, ds9).

Not to be confused with the *frames* export (`export_run_frames` in station/app/frame_export.py,
`station export --format frames`): one FITS/TIFF/.npy file per frame plus a poses CSV, the
input format of `station import`. Cards in docs/run-format.md ("One-file FITS run").

Each step HDU also carries ``STEPJSON``, the step record exactly as stored in the step file
(with the frame timestamps), so `read_fits_run` gives back the `StepRecord`s. A last binary
table HDU ``EVENTS`` (format 2 on) holds the event log, one JSON event per row, so that
`restore_fits_run` (`station import --fits-run`) rebuilds the run directory: raw data, header,
config and events; results are not in the file and are recomputed from the raw data. Written
one step at a time (`astropy.io.fits.StreamingHDU`) into a temp name renamed when complete.

Hashes (format 2 on): the primary's ``HIERARCH RUN_SHA256`` is the SHA-256 of the ``RUNJSON``
and ``CONFIG`` card values, each step's ``HIERARCH SHA256`` that of its ``STEPJSON`` value
followed by its data bytes as stored, the event table's ``HIERARCH SHA256`` that of its rows;
the sidecar ``FILE.sha256`` holds the hash of the whole file. `verify_fits_run` (`station
verify FILE`) checks them; `read_fits_run` and `restore_fits_run` refuse a mismatch.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits
from astropy.io.fits.verify import VerifyError

from station.devices import STAGE_AXES
from station.errors import RunFileDamaged, RunFileError
from station.files import atomic_write_text, dumps, sha256_hex, utc_now_iso
from station.integrity import VerifyReport
from station.run_hdf5 import (
    AXIS_UNITS,
    exportable_run,
    restored_atomically,
    sidecar_problem,
    verify_export,
    write_sidecar,
    written_atomically,
)
from station.runfile import Run, StepRecord, software_versions

FITS_RUN_FORMAT = "star-calibration-station/fits-run"
FITS_RUN_FORMAT_VERSION = 2  # 2: the EVENTS table HDU after the steps
EVENTS_EXTNAME = "EVENTS"
# Cards every step HDU must have for `read_fits_run`.
STEP_CARDS: tuple[str, ...] = ("STEP", "LABEL", "EXPTIME", "STEPJSON")
FITS_BLOCK_BYTES = 2880


def export_fits_run(run_dir: str | Path, out: str | Path) -> Path:
    """Write run `run_dir` as one FITS file `out` (refused if `out` exists); return `out`."""
    run = exportable_run(run_dir, out)
    with written_atomically(out) as tmp:
        fits.PrimaryHDU(header=_primary_header(run)).writeto(tmp)
        for record in run.steps():  # one step in memory at a time
            hdu = fits.StreamingHDU(str(tmp), _step_header(record))
            hdu.write((record.frames ^ np.uint16(0x8000)).view(np.int16))  # BZERO = 32768
            hdu.close()
        rows = np.array([dumps(event) for event in run.events()], dtype=np.bytes_)
        hdu = fits.StreamingHDU(str(tmp), _events_header(rows))
        hdu.write(rows.view(np.uint8))
        hdu.close()
    write_sidecar(out)
    return Path(out)


def _stored_bytes(frames: np.ndarray) -> bytes:
    """The data bytes of a step HDU: big-endian 16-bit, offset by BZERO = 32768."""
    return (frames ^ np.uint16(0x8000)).astype(">u2").tobytes()


def _step_sha256(stepjson: str, data: bytes) -> str:
    return sha256_hex(stepjson.encode("utf-8") + data)


def _extension_cards(
    xtension: tuple[str, str],
    bitpix: tuple[int, str],
    naxis_comment: str,
    axes: list[tuple[int, str]],
) -> list[tuple[str, Any, str]]:
    """The mandatory cards that open an extension HDU, in the standard's order: XTENSION and
    BITPIX (value, comment), NAXIS and one NAXISn per axis of `axes` ((length, comment), fastest
    first), PCOUNT 0 and GCOUNT 1."""
    return [
        ("XTENSION", *xtension),
        ("BITPIX", *bitpix),
        ("NAXIS", len(axes), naxis_comment),
        *((f"NAXIS{i}", length, comment) for i, (length, comment) in enumerate(axes, 1)),
        ("PCOUNT", 0, ""),
        ("GCOUNT", 1, ""),
    ]


def _events_header(rows: np.ndarray) -> fits.Header:
    """Header of the event table: one row per event, its JSON (ASCII: non-ASCII characters are
    escaped by `dumps`) in the column ``EVENT``; `rows` is the ``bytes_`` array of the lines."""
    width = max(rows.dtype.itemsize, 1)
    cards = fits.Header()
    structure = _extension_cards(
        ("BINTABLE", "binary table extension"),
        (8, "bytes"),
        "table",
        [(width, "bytes per row"), (rows.size, "events")],
    )
    for key, value, comment in (
        *structure,
        ("TFIELDS", 1, ""),
        ("TTYPE1", "EVENT", "the event as JSON"),
        ("TFORM1", f"{width}A", ""),
        ("EXTNAME", EVENTS_EXTNAME, "the run's event log (events.jsonl)"),
    ):
        cards[key] = (value, comment)
    cards["HIERARCH SHA256"] = (sha256_hex(rows.tobytes()), "of the rows")
    return cards


def _primary_header(run: Run) -> fits.Header:
    header = run.header
    cards = fits.Header()
    cards["ORIGIN"] = ("star-calibration-station", "software that wrote the file")
    cards["DATE"] = (utc_now_iso()[:19], "[UTC] file written")
    cards["DATE-OBS"] = (str(header.get("created_utc", ""))[:19], "[UTC] run created")
    cards["OBSERVER"] = (_card_value(str(header.get("operator", ""))), "operator")
    cards["INSTRUME"] = (_card_value(str(header.get("bench_name", ""))), "bench name")
    cards["RUNFMT"] = (FITS_RUN_FORMAT, "file format")
    cards["RUNFMTV"] = (FITS_RUN_FORMAT_VERSION, "file format version")
    cards["RUNID"] = (run.run_id, "run id")
    cards["PROCEDUR"] = (run.procedure_name, "procedure")
    cards["RUNSTAT"] = (run.status(), "run status when exported")
    cards["NSTEPS"] = (run.n_steps, "number of step HDUs that follow")
    cards["HIERARCH SENSOR_SERIAL"] = (_card_value(str(header.get("sensor_serial", ""))), "")
    cards["HIERARCH CONFIG_SHA256"] = (str(header.get("config_sha256", "")), "of CONFIG")
    cards["SOFTWARE"] = (dumps(software_versions()), "JSON: versions of the exporter")
    cards["RUNJSON"] = (dumps(header), "JSON: run.json")
    cards["CONFIG"] = (json.dumps(run.config_text()), "JSON string: config.toml")
    cards["HIERARCH RUN_SHA256"] = (_primary_sha256(cards), "of RUNJSON and CONFIG")
    return cards


def _primary_sha256(cards: fits.Header) -> str:
    return sha256_hex((str(cards["RUNJSON"]) + str(cards["CONFIG"])).encode("utf-8"))


def _step_header(record: StepRecord) -> fits.Header:
    n, rows, cols = record.frames.shape
    cards = fits.Header()
    structure = _extension_cards(
        ("IMAGE", "image extension"),
        (16, "16-bit integers"),
        "frame cube",
        [(cols, "[px] window width (columns)"), (rows, "[px] window height (rows)"), (n, "frames")],
    )
    for key, value, comment in (
        *structure,
        ("BSCALE", 1, ""),
        ("BZERO", 32768, "unsigned 16-bit counts"),
        ("EXTNAME", f"STEP{record.index:06d}", "step HDU"),
        ("BUNIT", "adu", "detector counts"),
        ("STEP", record.index, "step index (1-based)"),
        ("LABEL", record.label, "step label"),
        ("ROLE", str(record.meta.get("role", "")), "step role"),
        ("EXPTIME", record.exposure_ms / 1e3, "[s] exposure time (read back)"),
        ("TSTART", record.t_start_s, "[s] bench clock at the step's start"),
        ("TSTOP", record.t_end_s, "[s] bench clock at the step's end"),
        ("ROICOL0", record.roi.col0, "[px] sensor column of the window's first column"),
        ("ROIROW0", record.roi.row0, "[px] sensor row of the window's first row"),
    ):
        cards[key] = (_card_value(value), comment)
    for prefix, pose, what in (
        ("POS", record.pose_readback, "read-back"),
        ("CMD", record.pose_commanded or {}, "commanded"),
    ):
        for axis in STAGE_AXES:
            if axis in pose:
                unit = AXIS_UNITS[axis]
                cards[f"{prefix}_{axis}"] = (float(pose[axis]), f"[{unit}] stage {axis} {what}")
    for key, value in record.collimator.items():
        if isinstance(value, (bool, int, float, str)):
            cards[f"HIERARCH COLLIMATOR {key.upper()}"] = (_card_value(value), "read back")
    step = {"info": record.info(), "timestamps_s": record.timestamps_s}
    cards["STEPJSON"] = (dumps(step), "JSON: the step record and frame timestamps [s]")
    digest = _step_sha256(str(cards["STEPJSON"]), _stored_bytes(record.frames))
    cards["HIERARCH SHA256"] = (digest, "of STEPJSON and the data")
    return cards


def _card_value(value: Any) -> Any:
    """FITS cards hold ASCII and no NaN: other characters are escaped, NaN is undefined."""
    if isinstance(value, str):
        return value.encode("ascii", "backslashreplace").decode("ascii")
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def read_fits_run(path: str | Path) -> tuple[dict[str, Any], str, Iterator[StepRecord]]:
    """The run header, config text and steps (read one at a time) of a one-file FITS run.

    A file that is not one, or a step HDU without the cards `STEP_CARDS`, raises
    `RunFileError` naming the file and the HDU.
    """
    path = Path(path)
    primary = _primary_of(path)
    try:
        header = json.loads(primary["RUNJSON"])
        config_text = json.loads(primary["CONFIG"])
    except json.JSONDecodeError as exc:
        raise RunFileDamaged(path, f"primary HDU: RUNJSON/CONFIG not JSON ({exc})", path) from None
    return header, config_text, _steps(path, int(primary["NSTEPS"]))


def _primary_of(path: Path) -> fits.Header:
    """The primary header of the one-file FITS run `path`, checked (`read_fits_run`)."""
    try:
        with open(path, "rb") as stream:
            primary = fits.Header.fromfile(stream)
    except (OSError, ValueError, EOFError, VerifyError) as exc:
        raise RunFileError(f"{path} is not a readable FITS file ({exc})") from None
    if primary.get("RUNFMT") != FITS_RUN_FORMAT:
        raise RunFileError(
            f"{path} is a FITS file but not a one-file FITS run (primary card RUNFMT is "
            f"{primary.get('RUNFMT')!r}, expected {FITS_RUN_FORMAT!r}); write one with "
            "`station export RUN --format fits-run`"
        )
    missing = [key for key in ("NSTEPS", "RUNJSON", "CONFIG") if key not in primary]
    if missing:
        raise RunFileError(f"{path}: the primary HDU lacks the cards {', '.join(missing)}")
    recorded = primary.get("RUN_SHA256")
    if recorded is not None and recorded != _primary_sha256(primary):
        raise RunFileDamaged(path, "primary HDU: RUNJSON/CONFIG SHA-256 mismatch", path)
    return primary


def restore_fits_run(path: str | Path, out: str | Path) -> Run:
    """Rebuild the run directory `out` from the one-file FITS run `path`: header (gaining
    ``imported_from``), config, steps and event log (gaining an ``imported`` event). The file
    holds no results: recompute them with `station analyze` (`station import --fits-run` does).
    `out` as in `restore_hdf5`; a damaged file leaves nothing behind."""
    path = Path(path)
    primary = _primary_of(path)
    if int(primary.get("RUNFMTV", 1)) < 2:
        raise RunFileError(
            f"{path} is a fits-run of format {primary.get('RUNFMTV', 1)}, which holds no "
            "event log, so the run cannot be restored from it; export the run again with "
            "this station (`station export RUN --format fits-run`), or use --format hdf5"
        )
    problem = sidecar_problem(path)
    if problem:
        raise RunFileDamaged(path, problem, path)
    n_steps = int(primary["NSTEPS"])
    header = json.loads(primary["RUNJSON"])
    imported_from = {"fits_run": str(path.resolve()), "exported_utc": primary.get("DATE")}
    with restored_atomically(out) as (tmp, run_dir):
        run = Run.create(
            tmp, {**header, "imported_from": imported_from}, json.loads(primary["CONFIG"])
        )
        for record in _steps(path, n_steps):  # one step in memory at a time
            run.write_step(record)
        events = read_fits_events(path, n_steps)
        atomic_write_text(run.events_path, "".join(dumps(event) + "\n" for event in events))
        with run.open_event_log() as log:
            log.append("imported", source=str(path.resolve()), n_steps=run.n_steps)
    return Run.open(run_dir)


def read_fits_events(path: str | Path, n_steps: int) -> list[dict[str, Any]]:
    """The event log from the ``EVENTS`` table after the `n_steps` step HDUs (format 2)."""
    path = Path(path)
    with open(path, "rb") as stream:
        for index in range(n_steps + 1):  # the primary, then each step: headers only
            cards = _next_header(stream, path, n_steps, index)
            stream.seek(_padded(_data_bytes(cards)), os.SEEK_CUR)
        cards = _next_header(stream, path, n_steps, n_steps + 1)
        hdu = f"HDU {n_steps + 1} ({cards.get('EXTNAME', 'no EXTNAME')})"
        where = f"{path}: {hdu}"
        if cards.get("EXTNAME") != EVENTS_EXTNAME or cards.get("TFORM1", "")[-1:] != "A":
            raise RunFileError(f"{where} is not the {EVENTS_EXTNAME} table of a fits-run")
        width, rows = int(cards["NAXIS1"]), int(cards["NAXIS2"])
        data = stream.read(width * rows)
    if len(data) != width * rows:
        raise RunFileDamaged(path, f"{hdu}: the file ends inside the event table (truncated)")
    recorded = cards.get("SHA256")
    if recorded is not None and sha256_hex(data) != recorded:
        raise RunFileDamaged(path, f"HDU {n_steps + 1} ({EVENTS_EXTNAME}): SHA-256 mismatch", path)
    try:
        return [
            json.loads(data[k * width : (k + 1) * width].rstrip(b"\0 ").decode("ascii"))
            for k in range(rows)
        ]
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFileError(f"{where}: an event is not JSON ({exc}); export the run again") from None


def _next_header(stream, path: Path, n_steps: int, index: int) -> fits.Header:
    """The header of HDU `index` (0 = primary) at the stream's position."""
    try:
        return fits.Header.fromfile(stream)
    except (OSError, ValueError, EOFError, VerifyError):
        raise RunFileError(
            f"{path}: NSTEPS says {n_steps} steps, the file ends (or is damaged) after HDU "
            f"{index - 1}: export the run again"
        ) from None


def _steps(path: Path, n_steps: int) -> Iterator[StepRecord]:
    """Step HDUs read from the byte stream one after the other (astropy's HDUList would keep
    every header it has read)."""
    with open(path, "rb") as stream:
        stream.seek(_padded(_data_bytes(fits.Header.fromfile(stream))), os.SEEK_CUR)
        for index in range(1, n_steps + 1):
            cards = _next_header(stream, path, n_steps, index)
            hdu = f"HDU {index} ({cards.get('EXTNAME', 'no EXTNAME')})"
            where = f"{path}: {hdu}"
            missing = [key for key in STEP_CARDS if key not in cards]
            if missing:
                raise RunFileError(
                    f"{where} lacks the cards {', '.join(missing)}; it is not a step of a "
                    "one-file FITS run"
                )
            layout = (cards.get("BITPIX"), cards.get("BZERO"), cards.get("BSCALE", 1))
            if layout != (16, 32768, 1) or cards.get("NAXIS") != 3:
                raise RunFileError(
                    f"{where}: BITPIX, BZERO, BSCALE = {layout}, NAXIS = {cards.get('NAXIS')}; "
                    "a step is a cube of unsigned 16-bit frames (16, 32768, 1; NAXIS = 3)"
                )
            shape = (cards["NAXIS3"], cards["NAXIS2"], cards["NAXIS1"])
            n_bytes = _data_bytes(cards)
            data = stream.read(n_bytes)
            if len(data) != n_bytes:
                raise RunFileDamaged(path, f"{hdu}: the file ends inside the frames (truncated)")
            recorded = cards.get("SHA256")
            if recorded is not None and _step_sha256(str(cards["STEPJSON"]), data) != recorded:
                raise RunFileDamaged(path, f"{hdu}: SHA-256 mismatch (altered since export)")
            stream.seek(_padded(n_bytes) - n_bytes, os.SEEK_CUR)
            frames = (np.frombuffer(data, ">u2") ^ np.uint16(0x8000)).astype(np.uint16)
            try:
                step = json.loads(cards["STEPJSON"])
                yield StepRecord.from_info(
                    step["info"],
                    frames.reshape(shape),
                    np.asarray(step["timestamps_s"], dtype=np.float64),
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise RunFileDamaged(path, f"{hdu}: STEPJSON unreadable ({exc})") from None


def _data_bytes(cards: fits.Header) -> int:
    """Bytes of an HDU's data (without padding) from BITPIX and NAXISn."""
    n_axes = int(cards.get("NAXIS", 0))
    count = math.prod(int(cards[f"NAXIS{k}"]) for k in range(1, n_axes + 1)) if n_axes else 0
    return abs(int(cards["BITPIX"])) // 8 * count


def _padded(n_bytes: int) -> int:
    """`n_bytes` rounded up to whole FITS blocks."""
    return -(-n_bytes // FITS_BLOCK_BYTES) * FITS_BLOCK_BYTES


# --------------------------------------------------------------------------- verify
def is_fits(path: str | Path) -> bool:
    """Whether `path` starts as a FITS file does (``SIMPLE  =``)."""
    try:
        with open(path, "rb") as stream:
            return stream.read(9) == b"SIMPLE  ="
    except OSError:
        return False


def verify_fits_run(path: str | Path) -> VerifyReport:
    """`station verify FILE.fits`: the sidecar's whole-file hash, then the primary, every step
    HDU and the event table against their SHA-256 cards (the first damaged HDU is named)."""
    read_errors = (OSError, ValueError, KeyError, TypeError, VerifyError)
    return verify_export(path, "HDUs", "FITS", read_errors, _verify_hdus)


def _verify_hdus(path: Path, report: VerifyReport) -> None:
    primary = _primary_of(path)
    if "RUN_SHA256" not in primary:
        report.indexed = False
    n_steps = int(primary["NSTEPS"])
    for _ in _steps(path, n_steps):
        report.n_files += 1
    if int(primary.get("RUNFMTV", 1)) >= 2:
        read_fits_events(path, n_steps)
    report.n_files += 2


__all__ = [
    "FITS_RUN_FORMAT",
    "STEP_CARDS",
    "export_fits_run",
    "read_fits_events",
    "read_fits_run",
    "restore_fits_run",
    "verify_fits_run",
]
