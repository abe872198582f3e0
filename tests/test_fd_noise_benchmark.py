"""benchmarks/fd_noise.py: separating the FD's spread over generated clips from that over references."""
from __future__ import annotations

import numpy as np

from benchmarks.fd_noise import mean_terms, spreads


def test_a_matrix_that_varies_by_reference_only_has_no_clips_spread():
    # rows: generated seeds, columns: reference seeds
    fd = np.array([[10.0, 30.0, 20.0]] * 3)
    by_clips, by_reference = spreads(fd)
    assert by_clips == 0.0 and by_reference == 20.0


def test_a_matrix_that_varies_by_clips_only_has_no_reference_spread():
    fd = np.array([[10.0] * 3, [14.0] * 3, [11.0] * 3])
    assert spreads(fd) == (4.0, 0.0)


def test_the_spreads_are_averaged_over_the_other_seed():
    fd = np.array([[0.0, 2.0], [4.0, 10.0]])
    # over clips at each reference: 4 and 8; over references at each clips seed: 2 and 6
    assert spreads(fd) == (6.0, 4.0)


def test_the_mean_term_is_the_squared_distance_of_the_means():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((200, 3)), rng.standard_normal((200, 3)) + [3.0, 0.0, 0.0]
    (term,) = mean_terms([b], [a])
    assert term == np.sum((b.mean(0) - a.mean(0)) ** 2) and 8.0 < term < 10.0
