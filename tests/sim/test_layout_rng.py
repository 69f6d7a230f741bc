import numpy as np
import pytest

from sim.layout import Layout, pack_lanes, unpack_lanes
from numba import njit

from sim.rng import normal_approx, stream_keys, uniform


@njit
def _draws(key, n):
    u = np.empty(n)
    z = np.empty(n)
    for k in range(n):
        u[k] = uniform(key, np.uint64(k))
        z[k] = normal_approx(key, np.uint64(k))
    return u, z


@pytest.mark.parametrize("B, W", [(1, 1), (5, 8), (16, 8), (17, 4)])
def test_pack_unpack_roundtrip_and_padding(B, W):
    rows = np.arange(B * 3, dtype=float).reshape(B, 3)
    bank = pack_lanes(rows, W)
    assert bank.size == -(-B // W) * W * 3
    np.testing.assert_array_equal(unpack_lanes(bank, 3, W, B), rows)
    # field-major inside a tile: lane i of field f of tile 0 at f*W + i
    assert bank[1 * W + 0] == rows[0, 1]
    padded = unpack_lanes(bank, 3, W, -(-B // W) * W)
    np.testing.assert_array_equal(padded[B:], np.repeat(rows[-1:], padded.shape[0] - B, axis=0))


def test_layout_sections():
    lay = Layout.of(a=("x", "y"), b=("z",))
    assert lay.n_fields == 3 and lay["b"].offset == 2 and lay["a"].index("y") == 1
    with pytest.raises(KeyError, match="sections are"):
        lay["c"]


def test_counter_rng_is_uniform_and_normal():
    key = stream_keys(7, [0], 1)[0, 0]
    u, z = _draws(key, 20000)
    assert 0.0 <= u.min() and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.003
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1.0) < 0.02
    assert np.max(np.abs(z)) <= 2 * np.sqrt(3)
    # keys: vehicle v's streams are the same whatever else is in the batch
    np.testing.assert_array_equal(stream_keys(7, [3], 4), stream_keys(7, [0, 1, 2, 3], 4)[3:])
