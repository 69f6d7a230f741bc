"""sim.analysis: the mode's low-pass and the filter design it keeps."""

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

from sim.analysis import mode_filter_sos, mode_lowpass


def test_mode_lowpass_and_the_filter_it_keeps():
    x = np.random.default_rng(1).standard_normal(5000)
    assert np.array_equal(mode_lowpass(x, 1e-3, 7.0), sosfiltfilt(butter(4, 14.0, fs=1000.0, output="sos"), x))
    sos = mode_filter_sos(1e-3, 7.0)
    sos[:] = 0.0  # a copy: the kept design is not changed by its caller
    assert np.array_equal(mode_filter_sos(1e-3, 7.0), butter(4, 14.0, fs=1000.0, output="sos"))
    assert np.array_equal(mode_filter_sos(1e-3, 300.0), butter(4, 450.0, fs=1000.0, output="sos"))  # 0.9 x Nyquist
    with pytest.raises(ValueError, match="f0_hz"):
        mode_filter_sos(1e-3, 450.0)
    with pytest.raises(ValueError, match="1-D"):
        mode_lowpass(np.zeros((2, 100)), 1e-3, 7.0)
