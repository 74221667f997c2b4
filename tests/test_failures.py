"""Failure kinds (``benchmarks.failures``) and the input-range statistics (``studies.input_ranges``)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.failures import timeout_kind
from studies.input_ranges import nearest_distance, out_of_range, pooled


def test_a_time_out_is_stuck_missed_or_slow():
    dt = 0.2
    closing = list(np.linspace(50.0, 20.0, 40))
    assert timeout_kind([5.0] * 25 + [0.1] * 15, closing, dt) == "stuck"  # the last 3 s below 0.5 m/s
    assert timeout_kind([5.0] * 26 + [0.1] * 14, closing, dt) == "slow"  # 2.8 s: not stuck yet
    passed = list(np.linspace(50.0, 2.0, 30)) + list(np.linspace(2.0, 12.0, 10))  # closest 2 m, ended 12 m
    assert timeout_kind([5.0] * 40, passed, dt) == "missed goal"
    assert timeout_kind([5.0] * 40, passed[:-5], dt) == "slow"  # within MISSED_MARGIN of its closest


def test_nearest_distance_is_the_brute_force_minimum():
    rng = np.random.default_rng(0)
    queries, reference = rng.normal(size=(700, 5)), rng.normal(size=(90, 5))
    brute = np.linalg.norm(queries[:, None] - reference[None], axis=-1).min(1)
    assert np.allclose(nearest_distance(queries, reference, chunk=256), brute, atol=1e-9)
    assert np.allclose(nearest_distance(reference, reference), 0.0, atol=1e-6)


def test_out_of_range_counts_states_outside_the_four_s_percentiles():
    seen = [{"x": float(v)} for v in np.arange(1001)]  # 0.5th..99.5th percentile: 5 to 995
    low, high, share = out_of_range(seen, [{"x": 1.0}, {"x": 500.0}, {"x": 999.0}, {"x": 600.0}], "x")
    assert (low, high) == pytest.approx((5.0, 995.0)) and share == 50.0
    assert out_of_range(seen, [{"image_novelty": 0.5}, {"image_novelty": 1.5}], "image_novelty")[2] == 50.0


def test_pooled_averages_4x4_blocks():
    image = np.zeros((80, 80), np.uint8)
    image[:4, :4] = 255
    image[4:8, :4] = 51
    p = pooled(image)
    assert p.shape == (400,) and p[0] == pytest.approx(1.0) and p[20] == pytest.approx(0.2) and p[1:20].sum() == 0
