"""The catalog read, the solver database (built once, then loaded from the cache) and the
identification, all against tetra3rs itself (no mocks)."""

from __future__ import annotations

import numpy as np
import pytest

from procedures.sky.catalog import read_catalog, solver_database
from station.analysis.metrics import rotation_angle_rad


@pytest.fixture(scope="module")
def catalog():
    return read_catalog(6.5)


def test_catalog_places_agree_with_tetra3rs_at_its_epoch(catalog, db_cache):
    db, _, _ = solver_database(22.0, 18.0, 6.5, db_cache)
    epoch = db.parameters["epoch_proper_motion_year"]
    assert db.num_stars == len(catalog.ids)
    for ra, dec in ((10.0, 10.0), (100.0, 20.0), (250.0, -60.0), (80.0, 85.0)):
        stars = db.cone_search(ra, dec, 6.0)
        assert len(stars) >= 10
        ids = np.array([s.id for s in stars])
        ours = catalog.directions(ids, epoch)
        theirs = np.array(
            [
                [np.cos(np.radians(s.dec_deg)) * np.cos(np.radians(s.ra_deg)),
                 np.cos(np.radians(s.dec_deg)) * np.sin(np.radians(s.ra_deg)),
                 np.sin(np.radians(s.dec_deg))]
                for s in stars
            ]
        )  # fmt: skip
        sep_arcsec = np.degrees(np.linalg.norm(np.cross(ours, theirs), axis=1)) * 3600
        assert sep_arcsec.max() < 0.1  # tetra3rs stores float32 degrees (0.03 arcsec)
        mags = catalog.mag[catalog.index_of(ids)]
        assert np.allclose(mags, [s.magnitude for s in stars], atol=1e-5)


def test_proper_motion_moves_a_fast_star(catalog):
    fast = int(np.argmax(np.hypot(catalog.pmra_mas_yr, catalog.pmdec_mas_yr)))
    pm_mas = float(np.hypot(catalog.pmra_mas_yr[fast], catalog.pmdec_mas_yr[fast]))
    a, b = (
        catalog.directions([catalog.ids[fast]], 2016.0),
        catalog.directions([catalog.ids[fast]], 2026.0),
    )
    moved_mas = np.degrees(np.linalg.norm(np.cross(a, b))) * 3600e3
    assert moved_mas == pytest.approx(10 * pm_mas, rel=1e-3)


def test_database_is_built_once_then_loaded(tmp_path):
    _, path, built = solver_database(22.0, 18.0, 5.0, tmp_path)
    assert built and path.is_file()
    db, again, built_again = solver_database(22.0, 18.0, 5.0, tmp_path)
    assert again == path and not built_again and db.num_stars > 100
    _, other, _ = solver_database(22.0, 18.0, 5.5, tmp_path)  # other parameters, other key
    assert other != path


def test_identification_of_a_synthetic_field(catalog, db_cache):
    """Pinhole centroids of the catalog stars in a 20 deg field: tetra3rs identifies them
    with the right ids and attitude."""
    import tetra3rs

    db, _, _ = solver_database(22.0, 18.0, 6.5, db_cache)
    f_px, size = 1450.0, 512
    ra0, dec0 = np.radians(123.0), np.radians(-35.0)
    z = np.array([np.cos(dec0) * np.cos(ra0), np.cos(dec0) * np.sin(ra0), np.sin(dec0)])
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    rotation = np.vstack([x, np.cross(z, x), z])  # ICRS -> camera (tetra3rs frame)
    d = catalog.directions(catalog.ids, 2026.0) @ rotation.T
    front = d[:, 2] > 0.5
    px = f_px * d[front, :2] / d[front, 2:]
    on = np.all(np.abs(px) < size / 2, axis=1)
    ids, px, mag = catalog.ids[front][on], px[on], catalog.mag[front][on]
    cents = [tetra3rs.Centroid(float(a), float(b), brightness=float(10 ** (-0.4 * m)))
             for (a, b), m in zip(px, mag)]  # fmt: skip
    camera = tetra3rs.CameraModel(focal_length_px=f_px, image_width=size, image_height=size)
    solve = db.solve_from_centroids(cents, camera_model=camera)
    assert solve, solve.status
    matched = np.asarray(solve.matched_centroids)
    assert len(matched) >= min(100, len(ids))  # it verifies up to 150 stars per field
    assert np.array_equal(np.asarray(solve.matched_catalog_ids), ids[matched])
    delta = np.asarray(solve.rotation_matrix_icrs_to_camera) @ rotation.T
    assert np.degrees(rotation_angle_rad(delta)) * 3600 < 5.0
