"""Detector model and keyed randomness: statistics within >= 4 sigma, fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.detector import Detector, DetectorSpec, pixel_normal
from sim_backend.rng import frame_rng

ROI = (100, 200, 200, 100)  # 20 000 pixels


def flat(value: float) -> np.ndarray:
    return np.full((ROI[3], ROI[2]), value)


def test_mean_and_variance_match_the_model():
    spec = DetectorSpec(read_noise_e=5.0, dark_current_e_per_s=20.0, gain_e_per_adu=2.0)
    det = Detector(spec, 1024, 1024, seed=5)
    signal_e, background_e, exposure_s = 800.0, 150.0, 0.5
    frames = np.stack(
        [
            det.expose(flat(signal_e), exposure_s, ROI, frame_rng(9, 0, k), background_e)
            for k in range(5)
        ]
    ).astype(np.float64)
    n = frames.size
    electrons = signal_e + background_e + 20.0 * exposure_s
    mean_adu = electrons / 2.0 + 100.0
    var_adu = electrons / 4.0 + 25.0 / 4.0 + 1.0 / 12.0  # shot + read + ADC rounding
    assert abs(frames.mean() - mean_adu) < 4.5 * np.sqrt(var_adu / n)
    assert abs(frames.var(ddof=1) - var_adu) < 4.5 * var_adu * np.sqrt(2.0 / (n - 1))


def test_noise_off_gives_the_rounded_expected_value():
    spec = DetectorSpec(noise=False, gain_e_per_adu=3.0, bias_adu=50.0, dark_current_e_per_s=2.0)
    det = Detector(spec, 1024, 1024, seed=1)
    signal = np.linspace(0.0, 3000.0, ROI[2] * ROI[3]).reshape(ROI[3], ROI[2])
    frame = det.expose(signal, 1.5, ROI, frame_rng(1, 0, 0))
    assert frame.dtype == np.uint16 and frame.shape == (ROI[3], ROI[2])
    # bit-exact: noise off: rint of elementwise IEEE arithmetic in the code's order, any CPU
    assert np.array_equal(frame, np.rint((signal + 3.0) / 3.0 + 50.0).astype(np.uint16))


def test_full_well_and_adc_saturate():
    det = Detector(DetectorSpec(noise=False, gain_e_per_adu=8.0), 512, 512, seed=1)
    roi = (0, 0, 3, 1)
    frame = det.expose(np.array([[1e3, 5e4, 1e6]]), 0.0, roi, frame_rng(1, 0, 0))
    assert list(frame[0]) == [225, 2600, 2600]  # 1000/8 + 100; full well 20000/8 + 100
    det_adc = Detector(DetectorSpec(gain_e_per_adu=1.0), 512, 512, seed=1)
    frame = det_adc.expose(np.full((1, 3), 1e6), 0.0, roi, frame_rng(1, 0, 0))
    assert (frame == 4095).all()  # full well 20100 ADU is above the 12-bit range


def test_prnu_is_fixed_per_sensor_pixel_whatever_the_window():
    det = Detector(DetectorSpec(prnu_rms=0.02), 2336, 2336, seed=42)
    big = det.prnu_gain((0, 0, 300, 300))
    # bit-exact: keyed per-pixel draws on one machine: a window is a crop of them, exact
    assert np.array_equal(det.prnu_gain((120, 40, 7, 9)), big[40:49, 120:127])
    n = big.size
    assert abs(big.mean() - 1.0) < 4.5 * 0.02 / np.sqrt(n)
    assert abs(big.std() - 0.02) < 4.5 * 0.02 / np.sqrt(2 * n)
    other = Detector(DetectorSpec(prnu_rms=0.02), 2336, 2336, seed=43).prnu_gain((0, 0, 300, 300))
    assert abs(np.corrcoef(big.ravel(), other.ravel())[0, 1]) < 4.5 / np.sqrt(n)
    assert not np.array_equal(det.prnu_gain((2300, 2300, 30, 30)), big[:30, :30])


def test_prnu_scales_the_signal():
    spec = DetectorSpec(noise=False, prnu_rms=0.05, dark_current_e_per_s=0.0, bias_adu=0.0)
    det = Detector(spec, 1024, 1024, seed=3)
    frame = det.expose(flat(1000.0), 1.0, ROI, frame_rng(1, 0, 0))
    # bit-exact: rint of one correctly rounded product: exact on any CPU
    assert np.array_equal(frame, np.rint(1000.0 * det.prnu_gain(ROI)).astype(np.uint16))


def test_pixel_normal_is_standard_normal():
    rows, cols = np.mgrid[0:400, 0:400]
    z = pixel_normal(7, "test", rows, cols).ravel()
    n = z.size
    assert abs(z.mean()) < 4.5 / np.sqrt(n)
    assert abs(z.var() - 1.0) < 4.5 * np.sqrt(2.0 / n)
    assert abs((np.abs(z) > 1.96).mean() - 0.05) < 4.5 * np.sqrt(0.05 * 0.95 / n)
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 4.5 / np.sqrt(n)


def test_frames_are_reproducible_from_their_key():
    det = Detector(DetectorSpec(), 512, 512, seed=1)
    roi = (10, 10, 16, 16)
    signal = np.full((16, 16), 300.0)
    first = det.expose(signal, 0.1, roi, frame_rng(3, 4, 5))
    for k in range(3):  # other draws in between do not matter
        det.expose(signal, 0.1, roi, frame_rng(3, 4, k))
    # bit-exact: keyed randomness on one machine: exact by design
    assert np.array_equal(det.expose(signal, 0.1, roi, frame_rng(3, 4, 5)), first)
    assert not np.array_equal(det.expose(signal, 0.1, roi, frame_rng(3, 4, 6)), first)
    assert not np.array_equal(det.expose(signal, 0.1, roi, frame_rng(3, 5, 5)), first)


def test_streams_and_keys_give_independent_generators():
    keys = [(1, 0, 0, "camera"), (1, 0, 0, "stage"), (2, 0, 0, "camera"), (1, 1, 0, "camera")]
    draws = {key: frame_rng(*key[:3], stream=key[3]).random(4).tolist() for key in keys}
    assert len({tuple(v) for v in draws.values()}) == len(draws)
    with pytest.raises(ValueError):
        frame_rng(-1, 0, 0)


def test_bad_arguments_are_rejected():
    det = Detector(DetectorSpec(), 64, 64, seed=1)
    with pytest.raises(ValueError, match="shape"):
        det.expose(np.zeros((3, 3)), 0.1, (0, 0, 4, 3), frame_rng(1, 0, 0))
    with pytest.raises(ValueError, match="outside"):
        det.expose(np.zeros((3, 4)), 0.1, (62, 0, 4, 3), frame_rng(1, 0, 0))
