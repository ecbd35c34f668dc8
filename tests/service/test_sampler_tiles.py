"""Tiled evaluation: a large block cut into row tiles run concurrently must give exactly one call's answer."""

from __future__ import annotations

import numpy as np
import pytest

from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import MIN_TILED_ROWS, Sampler, plan_tiles, segment_for


def _rows(tiles, batch: int, chains: int) -> np.ndarray:
    covered = np.zeros((batch, chains), dtype=int)
    for states, chain_range in tiles:
        covered[states, chain_range] += 1
    return covered


@pytest.mark.parametrize(
    ("batch", "chains", "workers"),
    [(1, 16, 2), (1, 64, 2), (1, 1000, 2), (3, 100, 2), (64, 64, 2), (16, 64, 4), (2, 600, 3), (7, 1, 2)],
)
def test_tiles_cover_every_chain_once_in_contiguous_views(batch, chains, workers):
    tiles = plan_tiles(batch, chains, workers)
    assert (_rows(tiles, batch, chains) == 1).all()
    assert len(tiles) >= min(workers, batch * chains)
    block = np.zeros((batch, chains, 3), dtype=np.float32)
    for states, chain_range in tiles:
        view = block[states, chain_range]
        assert view.flags.c_contiguous and view.size > 0
        # A tile is whole states or a chain range of a single state.
        assert chain_range == slice(0, chains) or states.stop - states.start == 1


def test_tiles_are_about_the_target_size():
    sizes = [(s.stop - s.start) * (c.stop - c.start) for s, c in plan_tiles(64, 64, 2)]
    assert len(sizes) == 16 and set(sizes) == {256}
    assert len(plan_tiles(1, 2048, 2)) == 8


@pytest.mark.parametrize("algo", ["irvs", "ibc"])
@pytest.mark.parametrize("threads", [1, 2])
def test_a_tiled_block_gives_the_same_answer_as_one_call(tiny_models, algo, threads):
    spec = SamplerSpec(steps=5, num_samples=64)
    batch = MIN_TILED_ROWS // 64 + 3  # above the threshold, and not a multiple of the tile size
    model = load_model(tiny_models[algo], threads=threads)
    obs = np.random.default_rng(0).standard_normal((batch, model.card.obs_dim)).astype(np.float32)

    def segments():  # fresh generators per call: two requests with their own seeds and tilts
        return [segment_for(5, 0.0, 1), segment_for(batch - 5, 2.0, 2)]

    one_call = Sampler(model, min_tiled_rows=None)
    want = one_call.sample_segments(obs, spec, segments())
    assert not one_call._buffers_for(batch, 64).tile_runners
    tiled = Sampler(model)
    got = tiled.sample_segments(obs, spec, segments())
    assert len(tiled._buffers_for(batch, 64).tile_runners) >= 2
    np.testing.assert_array_equal(got.actions, want.actions)
    np.testing.assert_array_equal(got.energies, want.energies)
    if algo == "irvs":
        np.testing.assert_array_equal(got.returns, want.returns)
