"""Generator states from checkpoints: exact on the same kind of device, seeded from the state
on another (a CUDA generator's state is 16 bytes, a CPU one's 5056)."""

import pytest
import torch

from flockrl.rng import restore_generator, seed_from_state, stream_seed

FOREIGN = torch.arange(16, dtype=torch.uint8)  # the size of a CUDA (Philox) generator's state


def test_a_state_of_the_same_kind_continues_the_stream_exactly() -> None:
    g = torch.Generator().manual_seed(5)
    torch.rand(7, generator=g)
    saved = g.get_state()
    expected = torch.rand(100, generator=g)
    other = torch.Generator().manual_seed(99)
    assert restore_generator(other, saved) is True
    assert torch.equal(torch.rand(100, generator=other), expected)


def test_a_state_of_another_kind_seeds_the_generator_from_its_bytes() -> None:
    a, b = torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)
    assert restore_generator(a, FOREIGN) is False
    assert restore_generator(b, FOREIGN.clone()) is False
    assert torch.equal(torch.rand(50, generator=a), torch.rand(50, generator=b))  # determined
    c = torch.Generator()
    restore_generator(c, FOREIGN.flip(0))  # another saved state, another stream
    assert not torch.equal(torch.rand(50, generator=c), torch.rand(50, generator=a))
    assert 0 <= seed_from_state(FOREIGN) < 2**63


def test_what_is_not_a_generator_state_is_refused_by_name() -> None:
    g = torch.Generator()
    with pytest.raises(ValueError, match="rng.explore: expected a generator state"):
        restore_generator(g, torch.zeros(5056), "rng.explore")
    with pytest.raises(ValueError, match="rng.sample: expected a generator state"):
        restore_generator(g, [1, 2, 3], "rng.sample")  # type: ignore[arg-type]


def test_stream_seeds_are_fixed_63_bit_and_apart_across_names_and_seeds() -> None:
    """Pinned values (a changed hash would silently change every run's draws), 63 bits (torch
    and numpy take them), and no collision among neighbouring seeds and the trainer's names."""
    assert stream_seed(0, "torch") == 2550484503318854910
    assert stream_seed(1, "env") == 785161267021851944
    names = ("torch", "env", "explore", "sample")
    seeds = {stream_seed(s, n) for s in range(100) for n in names}
    assert len(seeds) == 400 and all(0 <= v < 2**63 for v in seeds)
    assert stream_seed(0, "explore") != stream_seed(1, "torch")
    with pytest.raises(TypeError, match="seed must be an int"):
        stream_seed(1.5, "torch")  # type: ignore[arg-type]
