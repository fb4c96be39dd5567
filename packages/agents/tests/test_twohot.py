import torch

from endonav.agents.twohot import soft_ce, symexp, symlog, two_hot, two_hot_inv

BINS = (101, -10.0, 10.0)


def test_symexp_inverts_symlog():
    x = torch.tensor([-1e4, -3.5, -1e-3, 0.0, 2e-2, 7.0, 5e3], dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-12)


def test_two_hot_puts_unit_mass_on_the_two_neighbouring_bins():
    x = torch.tensor([-20.0, -0.7, 0.0, 0.33, 3.0, 100.0])
    code = two_hot(x, *BINS)
    assert torch.allclose(code.sum(-1), torch.ones(6))
    assert ((code > 0).sum(-1) <= 2).all()
    # symlog(0.33) = 0.2852 lies 0.426 of the way from bin 51 (0.2) to bin 52 (0.4)
    pos = (float(symlog(torch.tensor(0.33))) + 10) / 0.2
    assert abs(code[3, 51] - (52 - pos)) < 1e-5 and abs(code[3, 52] - (pos - 51)) < 1e-5


def test_two_hot_round_trip_recovers_the_scalar():
    x = torch.linspace(-500, 500, 1001, dtype=torch.float64)
    back = two_hot_inv(torch.log(two_hot(x, *BINS) + 1e-30), *BINS)
    # decoding is linear in the bins (in symlog space), so the round trip is exact up to eps
    assert torch.allclose(back, x, rtol=1e-9, atol=1e-9)


def test_soft_ce_is_smallest_at_the_target():
    x = torch.tensor([1.7])
    target_logits = torch.log(two_hot(x, *BINS) + 1e-30)
    other_logits = torch.log(two_hot(torch.tensor([4.0]), *BINS) + 1e-30)
    assert soft_ce(target_logits, x, *BINS) < soft_ce(other_logits, x, *BINS)
