"""3-D surface renders with pyvista off-screen, always in a child process.

VTK segfaults when it cannot open an off-screen OpenGL context, and a segfault cannot be caught,
so the report first *probes* rendering in a child (``python -m station.report.render3d --probe``)
and then renders all surfaces in one more child (``... --job DIR --out DIR``). Every failure comes
back as a reason the report prints where the render would have been.

A job directory holds ``surfaces.npz`` (``z_<name>``, ``x_<name>``, ``y_<name>`` 2-D grids) and
``surfaces.json`` (``{name: {"title", "z_label"}}``); each surface becomes ``<out>/<name>.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import site
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PROBE_TIMEOUT_S = 60.0
RENDER_TIMEOUT_S = 180.0
WINDOW_PX = (900, 650)
# the folder the running `station` package was imported from: a checkout (handed to the render
# child, so it imports the same code whatever its working directory) or an installed site-packages
# (already on the child's path: not put in front of the standard library)
IMPORT_ROOT = Path(__file__).resolve().parents[2]
HELP_GL = (
    "VTK needs Mesa EGL for off-screen rendering (apt install libegl1 libegl-mesa0 "
    "libgl1-mesa-dri), or OSMesa (libosmesa6 with "
    "VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow)"
)


@dataclass(frozen=True)
class Surface:
    """A surface z(x, y) on a regular grid: 2-D arrays of one shape; units in the labels."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    title: str
    z_label: str


def child_command(args: list[str]) -> list[str]:
    """Command line of a render child process."""
    return [sys.executable, "-m", "station.report.render3d", *args]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    installed = {Path(p).resolve() for p in (*site.getsitepackages(), site.getusersitepackages())}
    if IMPORT_ROOT not in installed:
        paths = (str(IMPORT_ROOT), env.get("PYTHONPATH"))
        env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    return env


def _describe_exit(code: int, stderr: str) -> str:
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"the render process was killed by {name}"
    last = [line for line in stderr.strip().splitlines() if line.strip()]
    return f"the render process exited with code {code}" + (f": {last[-1]}" if last else "")


def _run_child(args: list[str], timeout_s: float) -> tuple[bool, str]:
    try:
        done = subprocess.run(
            child_command(args),
            env=_child_env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return False, f"the render process did not finish within {timeout_s:g} s"
    except OSError as exc:
        return False, f"the render process could not start ({exc})"
    if done.returncode != 0:
        return False, _describe_exit(done.returncode, done.stderr)
    return True, ""


def probe(timeout_s: float = PROBE_TIMEOUT_S) -> tuple[bool, str]:
    """Try one tiny off-screen render in a child. Returns (works, reason it does not)."""
    ok, reason = _run_child(["--probe"], timeout_s)
    if ok:
        return True, ""
    return False, f"off-screen 3-D rendering is not available here: {reason}. {HELP_GL}."


def render_surfaces(
    surfaces: dict[str, Surface], out_dir: Path, timeout_s: float = RENDER_TIMEOUT_S
) -> dict[str, tuple[Path | None, str]]:
    """Render each surface to ``out_dir/<name>.png`` in one child process.

    Returns ``{name: (png path, "")}`` or ``{name: (None, reason)}``. `name` must be a safe
    file stem (the caller sanitises it).
    """
    if not surfaces:
        return {}
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="station-render-") as job:
        arrays = {}
        spec = {}
        for name, surface in surfaces.items():
            arrays[f"x_{name}"], arrays[f"y_{name}"], arrays[f"z_{name}"] = (
                surface.x,
                surface.y,
                surface.z,
            )
            spec[name] = {"title": surface.title, "z_label": surface.z_label}
        np.savez(Path(job) / "surfaces.npz", **arrays)
        (Path(job) / "surfaces.json").write_text(json.dumps(spec), encoding="utf-8")
        for name in surfaces:
            (out_dir / f"{name}.png").unlink(missing_ok=True)
        ok, reason = _run_child(["--job", job, "--out", str(out_dir)], timeout_s)
    results: dict[str, tuple[Path | None, str]] = {}
    for name in surfaces:
        path = out_dir / f"{name}.png"
        if path.is_file():
            results[name] = (path, "")
        else:
            results[name] = (None, reason or "the render process wrote no image")
    return results


# ---------------------------------------------------------------- child side (imports pyvista)


def _plotter():
    import pyvista

    pyvista.OFF_SCREEN = True
    return pyvista, pyvista.Plotter(off_screen=True, window_size=WINDOW_PX)


def _probe_child() -> None:
    pyvista, plotter = _plotter()
    plotter.add_mesh(pyvista.Sphere())
    image = plotter.screenshot(return_img=True)
    plotter.close()
    if image is None or float(np.asarray(image).std()) == 0.0:
        raise SystemExit("the probe render came back blank")


def _render_child(job: Path, out_dir: Path) -> None:
    spec = json.loads((job / "surfaces.json").read_text(encoding="utf-8"))
    with np.load(job / "surfaces.npz", allow_pickle=False) as npz:
        grids = {name: (npz[f"x_{name}"], npz[f"y_{name}"], npz[f"z_{name}"]) for name in spec}
    for name, (x, y, z) in grids.items():
        pyvista, plotter = _plotter()
        span = float(max(np.ptp(x), np.ptp(y))) or 1.0
        z_range = float(np.ptp(z)) or 1.0
        # Height scaled to 40 % of the footprint; true values are the colours.
        height = (z - z.min()) / z_range * 0.4 * span
        grid = pyvista.StructuredGrid(x, -y, height)  # -y: image rows run downwards
        grid.point_data[spec[name]["z_label"]] = z.ravel(order="F")
        bar = {
            "title": spec[name]["z_label"],
            "fmt": "%.3g",
            "vertical": True,
            "position_x": 0.88,
            "position_y": 0.2,
            "height": 0.6,
            "width": 0.06,
        }
        low = min(0.0, float(z.min()))  # non-negative data: colour scale from 0
        plotter.add_mesh(
            grid,
            scalars=spec[name]["z_label"],
            cmap="viridis",
            smooth_shading=True,
            clim=(low, float(z.max())),
            scalar_bar_args=bar,
        )
        plotter.add_text(spec[name]["title"], font_size=11)
        plotter.view_isometric()
        plotter.camera.elevation = 15.0  # look a little more from above
        plotter.camera.zoom(0.95)
        plotter.screenshot(str(out_dir / f"{name}.png"))
        plotter.close()


def main(argv: list[str] | None = None) -> int:
    """Child entry point: ``--probe`` or ``--job DIR --out DIR``."""
    parser = argparse.ArgumentParser(prog="python -m station.report.render3d")
    parser.add_argument("--probe", action="store_true", help="one tiny off-screen render")
    parser.add_argument("--job", type=Path, help="directory with surfaces.npz and surfaces.json")
    parser.add_argument("--out", type=Path, help="directory for the PNG renders")
    args = parser.parse_args(argv)
    if args.probe:
        _probe_child()
    elif args.job and args.out:
        _render_child(args.job, args.out)
    else:
        parser.error("give --probe, or --job and --out")
    return 0


if __name__ == "__main__":
    sys.exit(main())
